"""`BuildSettings`: every setting of `epg build` and `build.main`, declared once with its flag.

Its own light module (no encoder, FAISS or SciPy import), so that `epg info` can print the
settings a map was built with (`epg.flags.changed_flags`) without loading the build.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from numpy.typing import ArrayLike

from epg.data.detect import FORMATS
from epg.data.options import ReaderOptions
from epg.flags import (
    DEVICE_HELP,
    count,
    existing_path,
    float_in,
    float_list,
    frame_range,
    non_negative_float,
    positive_float,
    setting,
)
from epg.geometry.grid import GridConfig
from epg.geometry.points import SCENE_CLOUD_VOXEL_M, VOXEL_RANGE
from epg.graph.codec import CodecSpec
from epg.graph.views import THUMBNAIL_PX, THUMBNAILS_BY_DEFAULT_UP_TO
from epg.mapping.sampler import DEFAULT_POLICY, MIN_REVISIT_S, POLICIES
from epg.presets import ENVIRONMENTS, INDOOR, OUTDOOR

SETTINGS_KEY = "settings"
"""The map's build record holds the `BuildSettings` it was built with here (`settings_record`:
what was asked; `config` beside it is what was decided from it and the datasets)."""
DEFAULT_SEMANTIC: str | None = None
DEFAULT_LOCALIZATION: str | None = None
"""None: the best encoder this machine has (`epg.encoders.choice`); 'none': no encoder."""


PRIOR_FIT_FRAMES = 200
"""Node frames (evenly spaced) that fit a vocabulary for encoders that need one."""


@dataclass(frozen=True)
class BuildSettings:
    """Every setting of a build, declared once: `main` reads them and `epg build`'s flags take
    their defaults from here (tests/test_defaults.py fails when a flag's default drifts).

    None means "decided from the datasets": the encoders (`epg.encoders.choice`), the format
    (detected), the up vector and environment (what the datasets declare), the cell size (the
    environment's). The angular cells, revisit time and policy default to `GridConfig` and
    `BuildConfig`, whose fields they are (`PRIOR_FIT_FRAMES`, `MIN_REVISIT_S`, `DEFAULT_POLICY`)."""

    semantic: str | None = setting(
        DEFAULT_SEMANTIC, metavar="NAME",
        help="semantic encoder or 'none' (default: clip when its weights are here, else conse)")
    localization: str | None = setting(
        DEFAULT_LOCALIZATION, metavar="NAME",
        help="localization encoder or 'none' (default: dinov2-vlad when its weights are here, else "
             "effnet-vlad)")
    format: str = setting("auto", choices=["auto", *FORMATS], help="dataset layout (default: detect it)")
    frames: slice | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        type=frame_range, metavar="A:B", help="frame indices A to B-1 of each dataset")
    offsets: Sequence[tuple[float, float, float]] | None = setting(
        flag="--offset", type=float_list(3), action="append", metavar="X,Y,Z",
        help="world offset of each dataset, in order (repeat per dataset)")
    """World offset of each dataset, in order."""
    up: ArrayLike | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        type=float_list(3), metavar="X,Y,Z", help="world up vector (default: the dataset's, else 0,0,1)")
    environment: str | None = setting(
        choices=list(ENVIRONMENTS),
        help="grid and vote presets (default: what the dataset declares: KITTI outdoor, the others "
             "indoor, a folder's camera.json 'environment')")
    dl: float | None = setting(
        type=positive_float(),
        help=f"position cell size, metres (the environment's: {INDOOR.dl} indoor, {OUTDOOR.dl} outdoor)")
    dtheta_deg: float = setting(GridConfig.dtheta_deg, type=float_in(0, 180, low_open=True),
                                help="yaw cell size ({default:g})")
    dphi_deg: float = setting(GridConfig.dphi_deg, type=float_in(0, 180, low_open=True),
                              help="pitch ring height ({default:g})")
    min_revisit_s: float = setting(MIN_REVISIT_S, type=non_negative_float(),
                                   help="a cell written less than this ago is not rewritten ({default:g})")
    policy: str = setting(DEFAULT_POLICY, choices=POLICIES,
                          help="on a revisit: replace the node (latest) or keep the better-centred")
    edge_max_angle_deg: float | None = setting(flag=False)
    prior_fit_frames: int = setting(PRIOR_FIT_FRAMES, flag=False)
    scale: float | None = setting(
        type=positive_float(), metavar="METRES_PER_UNIT",
        help="for poses that are not metric (NeRF, colmap2nerf): metres per pose unit")
    """Metres per pose unit, for poses that are not metric (NeRF)."""
    scene_cloud: float | None = setting(
        type=float_in(*VOXEL_RANGE), nargs="?", const=SCENE_CLOUD_VOXEL_M, metavar="VOXEL",
        help="store a scene cloud (dataset mesh, else fused depth) for ICP re-localization and "
             f"visible-point disambiguation (voxel {SCENE_CLOUD_VOXEL_M:g} m)")
    """Voxel (metres) of a scene cloud stored with the map; None for none."""
    vocab: str | Path | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        type=existing_path, metavar="VOCAB.safetensors",
        help="a vocabulary from 'epg fit-vocab' for the localization encoder")
    device: str | None = setting(help=DEVICE_HELP, saved=False)
    batch_size: int = setting(16, type=count(1, 4096))
    codec: str | CodecSpec | None = setting(
        metavar="opqM|pqM", record=lambda c: CodecSpec.parse(c).name if isinstance(c, str) else c.name,
        help="store the embeddings as product-quantised codes, M bytes per modality (e.g. opq64; see "
             "'epg compress')")
    """e.g. `opq64`: store the embeddings as product-quantised codes (`epg.graph.codec`)."""
    keep_fp16: bool = setting(False, action="store_true", help="with --codec: keep fp16 beside the codes")
    ray: str | None = setting(
        nargs="?", const="", metavar="ADDRESS", saved=False,
        help="encode node frames on a Ray cluster (ADDRESS, 'auto' for the cluster 'ray start' joined, "
             "'local' for one in this process; default: Ray's choice); needs pip install 'epg[ray]'")
    """Encode the node frames on a Ray cluster at this address (`""` Ray's default, `auto`,
    `local`, `ray://...`), see `epg.mapping.distributed`; Ray started here is shut down after."""
    ray_workers: int | None = setting(type=count(1, 4096), metavar="N", saved=False,
                                      help="encoder actors on Ray (default: one per GPU, else one per CPU)")
    allow_download: bool = setting(
        False, action="store_true", saved=False,
        help="fetch missing weights of the encoders named (clip, dinov2-vlad) first; without it the "
             "build never downloads")
    reader_options: ReaderOptions | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        flag=False, nested=ReaderOptions)
    """What to take from ROS bags (topics, frames)."""
    thumbnails: int | None = setting(
        type=count(0, 1024), nargs="?", const=THUMBNAIL_PX, metavar="PX",
        help=f"store a JPEG thumbnail of every node (longest side PX, {THUMBNAIL_PX}) so the map shows "
             f"its nodes without its dataset; 0: none (default: on up to {THUMBNAILS_BY_DEFAULT_UP_TO} "
             "nodes)")
    """Longest side (pixels) of the JPEG thumbnail stored per node; 0 for none, None for
    `epg.graph.views.default_thumbnails` (on up to THUMBNAILS_BY_DEFAULT_UP_TO nodes)."""

    def config_fields(self) -> dict[str, Any]:
        """The grid and BuildConfig settings, for `default_build_config`."""
        names = ("dl", "dtheta_deg", "dphi_deg", "min_revisit_s", "policy", "edge_max_angle_deg",
                 "prior_fit_frames")
        return {name: getattr(self, name) for name in names}
