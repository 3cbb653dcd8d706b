"""`epg fit-vocab` as one library call: a VLAD vocabulary and its PCA fitted once on datasets,
reused by every build that passes it (`build.main(..., vocab=PATH)`, `epg build --vocab`), so
maps that will be merged share their localization embedding space (a map fitting its own PCA
keeps at most nodes - 1 dimensions, so two maps would not even agree on the size)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from epg import checks
from epg.data.detect import detect_format, open_sequence
from epg.data.options import ReaderOptions
from epg.encoders.base import Encoder, create_encoder
from epg.errors import EpgError
from epg.io.atomic import check_output
from epg.mapping.builder import image_batches


def main(datasets: Sequence[str | Path], output: str | Path, localization: str = "effnet-vlad",
         images: int = 200, frames: slice | None = None, format: str = "auto", device: str | None = None,
         log: Callable[[str], None] | None = None, reader_options: ReaderOptions | None = None,
         ) -> Encoder:
    """Fit the vocabulary of `localization` (and its PCA) on `images` frames spread evenly over
    the datasets' posed frames (`reader_options` for ROS bags), save them to `output` and
    return the fitted encoder."""
    checks.count("images", images, 1, 100_000)
    check_output(output, datasets, what="vocabulary")
    encoder = create_encoder(localization, **({"device": device} if device else {}))
    if not hasattr(encoder, "save_vocabulary") or not encoder.needs_prior_fit:
        raise EpgError(f"encoder '{localization}' has no vocabulary to fit")
    with ExitStack() as opened:
        loaders = []
        for path in datasets:
            sequence = opened.enter_context(open_sequence(
                path, detect_format(path) if format == "auto" else format, reader_options))
            loaders += [sequence.frame(int(i)).image
                        for i in sequence.pose_table().select(frames).indices]
        if not loaders:
            raise EpgError("no frames with poses in the given datasets")
        rows = np.unique(np.linspace(0, len(loaders) - 1, min(images, len(loaders))).astype(int))
        picked = [im for batch in image_batches([loaders[r] for r in rows], 16) for im in batch]
    (log or (lambda _m: None))(f"fitting the {encoder.name} vocabulary on {len(picked)} frames")
    encoder.fit_prior(picked)
    if getattr(encoder, "pca_dim", 0) and len(picked) > 1:
        encoder.fit_map(encoder.map_features(picked))
    encoder.save_vocabulary(output)
    return encoder
