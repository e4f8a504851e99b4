"""An in-memory level of detail seen as a node source (small layers, tests).

:func:`processing.lod.build_lod` cuts a cloud into chunks and each chunk into
nested voxel levels; the points of chunk ``c``, level ``l`` (those first kept
at that level) are one node here, whose parent is the same chunk's level
``l - 1``. The streamed view and its cache then treat a loaded file exactly
as a tile store or a COPC file.

Examples
--------
>>> import numpy as np
>>> from processing.lod import LodParams, build_lod
>>> points = np.random.default_rng(0).random((10_000, 3))
>>> source = source_from_lod(build_lod(points, LodParams(chunk_bits=1)))
>>> int(source.nodes.count.sum())
10000
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from processing.errors import InvalidParameterError
from processing.lod import LevelOfDetail
from processing.lodstream.nodes import LodNodes, MemorySource


def source_from_lod(
    lod: LevelOfDetail,
    values: dict[str, np.ndarray] | None = None,
    *,
    name: str = "layer",
    shift: np.ndarray | None = None,
) -> MemorySource:
    """The nodes (chunk, level) of a built level of detail.

    Parameters
    ----------
    lod
        A built :class:`processing.lod.LevelOfDetail` (its ``source`` holds the points).
    values
        Per-point fields, name -> (N, ...) array in the cloud's original order.
    name
        The layer's name (messages, the view).
    shift
        (3,) global = local + shift (default zeros).

    Returns
    -------
    MemorySource
        Nodes chunk after chunk, each chunk's levels coarse to fine (a parent
        before its children); a chunk's empty trailing levels are left out.
        Level ``l`` has spacing ``chunk_size / 2**l``; the last level (every
        remaining point) gets the finest voxel level's spacing shrunk by the
        square root of how many more points it adds (a surface's density).
        ``prefix_ok`` is False: inside a node the points are in Morton order,
        so a prefix would cover only part of the chunk.

    Raises
    ------
    InvalidParameterError
        A field whose length is not the cloud's.
    """
    n = len(lod.source)
    values = dict(values or {})
    for key, value in values.items():
        if len(value) != n:
            raise InvalidParameterError(
                f"The field {key!r} of {name} has {len(value):,} values for {n:,} points."
            )
    offsets = np.asarray(lod.offsets, dtype=np.int64)
    n_chunks, n_levels = offsets.shape[0], offsets.shape[1] - 1
    sizes = np.diff(offsets, axis=1)  # (C, L)
    # A chunk's nodes run up to its last non-empty level (empty middle levels stay,
    # so every node's parent is the level just above it).
    nonempty = sizes > 0
    last = n_levels - 1 - np.argmax(nonempty[:, ::-1], axis=1)
    keep = np.arange(n_levels)[None, :] <= last[:, None]
    chunk, level = np.nonzero(keep)  # row-major: chunk after chunk, levels ascending
    count = sizes[chunk, level]
    voxel = lod.chunk_size / 2.0 ** np.arange(n_levels, dtype=np.float64)
    spacing = voxel[level]
    if n_levels >= 2:
        # The last level is not a voxel level: estimate its spacing from the density
        # it adds over the finest voxel level (points per area on a surface).
        voxel_points = offsets[:, n_levels - 1] - offsets[:, 0]
        all_points = offsets[:, n_levels] - offsets[:, 0]
        ratio = np.sqrt(np.maximum(voxel_points, 1) / np.maximum(all_points, 1))
        final = level == n_levels - 1
        spacing[final] = voxel[n_levels - 2] * ratio[chunk[final]]
    first = np.concatenate(([0], np.cumsum(last + 1)[:-1]))  # each chunk's level-0 node
    parent = np.where(level == 0, -1, first[chunk] + level - 1)
    starts = offsets[chunk, level]
    node_offsets = np.append(starts, offsets[-1, -1] if n_chunks else 0)
    nodes = LodNodes(
        lo=lod.chunk_lo[chunk],
        hi=lod.chunk_hi[chunk],
        count=count,
        spacing=spacing,
        parent=parent,
        prefix_ok=False,
    )
    return MemorySource(
        nodes=nodes,
        points=lod.source,
        # The LOD's own sorted index, not an int64 copy: 4 bytes a point.
        order=lod.index,
        offsets=node_offsets,
        values=values,
        name=name,
        path=Path(name),
        shift=np.zeros(3) if shift is None else np.asarray(shift, dtype=np.float64).reshape(3),
    )
