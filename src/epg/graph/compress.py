"""A map's embeddings replaced (or joined) by product-quantised codes (`epg.graph.codec`).

The codec itself works on plain vectors; this module applies it to a map: which modalities
are compressed, which stay fp16 (see the small-map rule in `epg.graph.codec`), and which stored
extras go stale.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import cast

import numpy as np
from numpy.typing import NDArray

from epg.graph.codec import (
    MIN_CODEC_NODES,
    CodecError,
    CodecSpec,
    codebook_bytes,
    codec_changes,
    saves_bytes,
    train_codec,
)
from epg.graph.epg import STORED_INDEX_PREFIX, EmbeddingPoseGraph


def compress_graph(graph: EmbeddingPoseGraph, spec: CodecSpec = CodecSpec(), keep_fp16: bool = False,
                   modalities: list[str] | None = None, seed: int = 0, force: bool = False,
                   log: Callable[[str], None] = lambda _m: None) -> EmbeddingPoseGraph:
    """The map with each modality's embeddings product-quantised by a codec trained on them.

    `keep_fp16`: keep the fp16 vectors beside the codes (queries re-rank a short list with
    them); otherwise the codes replace them. A modality whose codebook would outweigh what
    its codes save (maps under ~2,000 nodes at the paper's dimensions) stays fp16 unless
    `force`; maps under MIN_CODEC_NODES nodes always do.
    A loaded map's fp16 rows are read once, in chunks whose pages are released
    (`PQCodec.encode`), and its poses stay as stored: the process holds the codes and one chunk,
    not a copy of the embeddings.
    Stored search indexes of the compressed modalities (`extra/index/<modality>`, fp16
    copies) are dropped, and so are the known/unknown thresholds (calibrated on the fp16
    embeddings: `epg compress` recalibrates them on the codes).
    """
    wanted = modalities if modalities is not None else sorted(graph.embeddings)
    coded = [f"{m} ({graph.codecs[m].name})" for m in (modalities or sorted(graph.codes))
             if m in graph.codes and m not in graph.embeddings]
    if coded and (not wanted or any(m not in graph.embeddings for m in wanted)):
        raise CodecError(f"the map is already compressed: its {', '.join(coded)} embeddings are "
                         "codes without fp16 vectors to train a codec on; compress the fp16 map "
                         "to change the codec")
    unknown = [m for m in wanted if m not in graph.embeddings]
    if unknown or not wanted:
        raise CodecError(f"map has no fp16 {', '.join(unknown) or 'embeddings'} to compress "
                         f"(it has: {', '.join(sorted(graph.embeddings)) or 'none'})")
    if len(graph) < MIN_CODEC_NODES:
        log(f"{len(graph)} nodes: fewer than {MIN_CODEC_NODES}, embeddings stay fp16")
        return graph
    embeddings, codes, codecs = dict(graph.embeddings), dict(graph.codes), dict(graph.codecs)
    for modality in wanted:
        vectors = graph.embeddings[modality]
        if not force and not saves_bytes(len(graph), vectors.shape[1], spec):
            log(f"{modality}: kept fp16 ({len(graph)} nodes: a {spec.name} codebook of "
                f"{codebook_bytes(len(graph), vectors.shape[1], spec) / 1e6:.2f} MB outweighs the "
                f"{vectors.nbytes / 1e6:.2f} MB of fp16 it would replace; force to compress anyway)")
            continue
        codec = train_codec(vectors, spec, seed)
        codes[modality] = codec.encode(vectors)
        codecs[modality] = codec
        if not keep_fp16:
            del embeddings[modality]
        log(f"{modality}: {codec.name} on {codec.dim}-d{codec_changes(codec, spec, len(graph))}, "
            f"{codec.code_size} B/node instead of {codec.dim * 2} B, codebook "
            f"{codec.state_bytes / 1e6:.2f} MB, trained on {codec.trained_on} nodes"
            + (f", replacing its {graph.codecs[modality].name} codes" if modality in graph.codes else ""))
    extras = {k: v for k, v in graph.extras.items() if k not in {STORED_INDEX_PREFIX + m for m in wanted}}
    poses = cast(NDArray[np.float64], graph.pose_table)  # as stored: no [N, 4, 4] matrices made
    return replace(graph, poses=poses, embeddings=embeddings, codes=codes, codecs=codecs, extras=extras,
                   build=graph.uncalibrated_build())
