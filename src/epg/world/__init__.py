"""Synthetic multi-room RGB-D worlds: scene, human-like walks, offscreen rendering, datasets.

`epg.world.generate.generate_world` writes a dataset; the modules are imported lazily so that
importing this package (and the CLI) does not load OpenGL, OpenCV or scikit-image.
"""

DEFAULT_SEED = 0
DEFAULT_ROOMS = 3
DEFAULT_FRAMES = 900
"""Frames per walk: 30 s at 30 Hz, enough for the map walk to tour three rooms and walk back
through them (revisits after more than 10 s)."""
DEFAULT_WIDTH = 640
DEFAULT_HEIGHT = 480
DEFAULT_JPEG_QUALITY = 90
MAX_ROOMS = 25
