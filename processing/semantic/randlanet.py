"""RandLA-Net semantic segmentation (PAPERS.md §3), written for BuildScan in plain torch.

The network follows the paper's description:

- input batch normalisation, then a shared MLP to 8 channels (the MLP before the backbone);
- 4 encoder layers, each a *dilated residual block* (two units of *local spatial
  encoding* + *attentive pooling*, with a residual shortcut) followed by random
  sampling that keeps 25% of the points, widths 8 -> 32 -> 128 -> 256 -> 512;
- a shared MLP 512 -> 512 (the MLP after the backbone);
- 4 decoder layers: nearest-neighbour (k = 1) upsampling, skip concatenation with
  the encoder features of that level, shared MLP;
- head (N, 64) -> (N, 32) -> dropout -> (N, classes).

Random sampling is a random permutation of the crop: level ``l + 1`` is the first
quarter of level ``l``, so the sampled points' neighbourhoods are a slice of the
neighbour table already built. All neighbour tables (KNN with ``k`` = 16 for the
blocks, k = 1 for upsampling) are built on the CPU with ``scipy.spatial.cKDTree``
by :meth:`RandLANet.prepare_batch`; the network then only gathers, so it runs on
CPU or GPU unchanged.

Examples
--------
>>> import numpy as np
>>> net = RandLANet(in_channels=4, n_classes=3)
>>> rng = np.random.default_rng(0)
>>> points = rng.uniform(-5, 5, (1024, 3)).astype(np.float32)
>>> batch = net.prepare_batch([points], [np.c_[points, points[:, 2:]]], rng=rng)
>>> tuple(net.eval()(batch).shape)
(1, 1024, 3)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from processing.errors import InvalidParameterError
from processing.progress import RandomLike, make_rng

#: PAPERS.md §3: KNN neighbourhoods of 16 points, 4 layers keeping 25% each.
DEFAULT_K = 16
DEFAULT_DECIMATION = 4
#: Encoder output widths (PAPERS.md §3: 8 -> 32 -> 128 -> 256 -> 512); each block's
#: attentive-pooling width is half its output, as in the paper's residual block.
ENCODER_WIDTHS = (32, 128, 256, 512)
STEM_WIDTH = 8
HEAD_WIDTHS = (64, 32)
DROPOUT = 0.5
#: LeakyReLU slope used throughout (the paper's shared MLPs use leaky ReLU).
_SLOPE = 0.2

_torch_module: Any = None


def _torch():
    """torch, imported on first use so importing this module stays cheap."""
    global _torch_module
    if _torch_module is None:
        import torch

        _torch_module = torch
    return _torch_module


def _build_classes():
    """Define the nn.Module classes once torch is imported (heavy import kept lazy)."""
    torch = _torch()
    nn = torch.nn

    class SharedMLP(nn.Module):
        """A per-point linear layer + batch norm (+ leaky ReLU) over the last axis."""

        def __init__(self, c_in: int, c_out: int, activation: bool = True) -> None:
            super().__init__()
            self.linear = nn.Linear(c_in, c_out, bias=False)
            self.norm = nn.BatchNorm1d(c_out)
            self.activation = nn.LeakyReLU(_SLOPE) if activation else nn.Identity()

        def forward(self, x):
            shape = x.shape
            y = self.norm(self.linear(x.reshape(-1, shape[-1])))
            return self.activation(y).reshape(*shape[:-1], -1)

    def gather(values, index):
        """values (B, N, C), index (B, M, K) -> (B, M, K, C)."""
        batch = torch.arange(values.shape[0], device=values.device).view(-1, 1, 1)
        return values[batch, index]

    class LocalSpatialEncoding(nn.Module):
        """Relative position encoding of each KNN neighbourhood, concatenated with its features.

        Encodes [p_i, p_ik, p_i - p_ik, |p_i - p_ik|] (10 channels) through a shared MLP
        to ``width`` channels (PAPERS.md §3).
        """

        def __init__(self, width: int) -> None:
            super().__init__()
            self.mlp = SharedMLP(10, width)

        def forward(self, geometry, neighbours, features):
            return torch.cat([self.mlp(geometry), gather(features, neighbours)], dim=-1)

    class AttentivePooling(nn.Module):
        """Softmax attention scores over the neighbours, weighted sum, shared MLP."""

        def __init__(self, c_in: int, c_out: int) -> None:
            super().__init__()
            self.score = nn.Linear(c_in, c_in, bias=False)
            self.mlp = SharedMLP(c_in, c_out)

        def forward(self, x):
            weights = torch.softmax(self.score(x), dim=2)
            return self.mlp((weights * x).sum(dim=2))

    class DilatedResidualBlock(nn.Module):
        """Two LocSE + attentive pooling units stacked, with a shortcut; output ``width``."""

        def __init__(self, c_in: int, width: int) -> None:
            super().__init__()
            half, quarter = width // 2, width // 4
            self.mlp_in = SharedMLP(c_in, quarter)
            self.encode_1 = LocalSpatialEncoding(quarter)
            self.pool_1 = AttentivePooling(2 * quarter, quarter)
            self.encode_2 = LocalSpatialEncoding(quarter)
            self.pool_2 = AttentivePooling(2 * quarter, half)
            self.mlp_out = SharedMLP(half, width, activation=False)
            self.shortcut = SharedMLP(c_in, width, activation=False)
            self.activation = nn.LeakyReLU(_SLOPE)

        def forward(self, xyz, neighbours, features):
            centre = xyz.unsqueeze(2).expand(-1, -1, neighbours.shape[2], -1)
            around = gather(xyz, neighbours)
            offset = centre - around
            geometry = torch.cat(
                [centre, around, offset, offset.norm(dim=-1, keepdim=True)], dim=-1
            )
            f = self.mlp_in(features)
            f = self.pool_1(self.encode_1(geometry, neighbours, f))
            f = self.pool_2(self.encode_2(geometry, neighbours, f))
            return self.activation(self.mlp_out(f) + self.shortcut(features))

    class Network(nn.Module):
        def __init__(
            self,
            in_channels: int,
            n_classes: int,
            k: int,
            decimation: int,
            encoder_widths: Sequence[int],
            stem_width: int,
            head_widths: Sequence[int],
            dropout: float,
        ) -> None:
            super().__init__()
            self.input_norm = nn.BatchNorm1d(in_channels)
            self.stem = SharedMLP(in_channels, stem_width)
            widths = [stem_width, *encoder_widths]
            self.encoder = nn.ModuleList(
                DilatedResidualBlock(widths[i], widths[i + 1]) for i in range(len(encoder_widths))
            )
            self.bottleneck = SharedMLP(widths[-1], widths[-1])
            # Skip features per level: the first block's output at full resolution, then
            # each block's pooled output; decoder layer j ends with its skip's width.
            skips = [widths[1], *widths[1:-1]]
            decoder: list[nn.Module] = []
            current = widths[-1]
            for skip in reversed(skips):
                decoder.append(SharedMLP(current + skip, skip))
                current = skip
            self.decoder = nn.ModuleList(decoder)
            head: list[nn.Module] = []
            for width in head_widths:
                head.append(SharedMLP(current, width))
                current = width
            self.head = nn.Sequential(*head)
            self.dropout = nn.Dropout(dropout)
            self.classifier = nn.Linear(current, n_classes)

        def forward(self, batch):
            features = batch["features"]
            b, n, c = features.shape
            x = self.input_norm(features.reshape(-1, c)).reshape(b, n, c)
            x = self.stem(x)
            skips = []
            for level, block in enumerate(self.encoder):
                x = block(batch["xyz"][level], batch["neighbours"][level], x)
                if level == 0:
                    skips.append(x)
                # Random sampling: max-pool each kept point's neighbourhood.
                x = gather(x, batch["pools"][level]).max(dim=2).values
                skips.append(x)
            x = self.bottleneck(skips.pop())
            for layer in self.decoder:
                skip = skips.pop()
                level = len(skips)
                up = batch["upsample"][level]
                x = gather(x, up.unsqueeze(-1)).squeeze(2)
                x = layer(torch.cat([skip, x], dim=-1))
            x = self.head(x)
            return self.classifier(self.dropout(x))

    return {
        "SharedMLP": SharedMLP,
        "LocalSpatialEncoding": LocalSpatialEncoding,
        "AttentivePooling": AttentivePooling,
        "DilatedResidualBlock": DilatedResidualBlock,
        "Network": Network,
    }


_classes: dict[str, type] | None = None


def layer_classes() -> dict[str, type]:
    """The torch module classes (SharedMLP, LocalSpatialEncoding, ..., Network)."""
    global _classes
    if _classes is None:
        _classes = _build_classes()
    return _classes


def level_sizes(
    n_points: int, n_layers: int = 4, decimation: int = DEFAULT_DECIMATION
) -> list[int]:
    """Points per level: N, N/4, N/16, ... (at least one point per level)."""
    sizes = [int(n_points)]
    for _ in range(n_layers):
        sizes.append(max(1, sizes[-1] // decimation))
    return sizes


def build_neighbour_tables(
    points: np.ndarray, k: int, decimation: int, n_layers: int
) -> dict[str, list[np.ndarray]]:
    """KNN tables of one randomly ordered crop, level by level (CPU, cKDTree).

    Returns lists per level ``l`` = 0..n_layers-1: ``xyz`` (N_l, 3), ``neighbours``
    (N_l, k_l) indices into level l, ``pools`` (N_{l+1}, k_l) neighbours of the kept
    points, ``upsample`` (N_l,) index of each level-l point's nearest kept point.
    """
    from scipy.spatial import cKDTree

    sizes = level_sizes(len(points), n_layers, decimation)
    tables: dict[str, list[np.ndarray]] = {"xyz": [], "neighbours": [], "pools": [], "upsample": []}
    current = points
    tree = cKDTree(current)
    for level in range(n_layers):
        k_level = min(k, len(current))
        _, neighbours = tree.query(current, k=k_level, workers=1)
        neighbours = np.asarray(neighbours, dtype=np.int64).reshape(len(current), k_level)
        kept = current[: sizes[level + 1]]
        kept_tree = cKDTree(kept)
        _, nearest = kept_tree.query(current, k=1, workers=1)
        tables["xyz"].append(current)
        tables["neighbours"].append(neighbours)
        tables["pools"].append(neighbours[: sizes[level + 1]])
        tables["upsample"].append(np.asarray(nearest, dtype=np.int64).reshape(-1))
        current, tree = kept, kept_tree
    return tables


class RandLANet:
    """Factory for the RandLA-Net torch module (see the module docstring).

    ``RandLANet(in_channels, n_classes, ...)`` returns a ``torch.nn.Module`` with
    ``config`` (the JSON-able constructor arguments), ``prepare_batch`` and
    ``forward(batch) -> (B, N, n_classes)`` logits.
    """

    architecture = "randlanet"

    def __new__(
        cls,
        in_channels: int,
        n_classes: int,
        *,
        k: int = DEFAULT_K,
        decimation: int = DEFAULT_DECIMATION,
        encoder_widths: Sequence[int] = ENCODER_WIDTHS,
        stem_width: int = STEM_WIDTH,
        head_widths: Sequence[int] = HEAD_WIDTHS,
        dropout: float = DROPOUT,
    ):
        if in_channels < 3 or n_classes < 1:
            raise InvalidParameterError(
                f"RandLA-Net needs >= 3 input channels and >= 1 class, got {in_channels}, "
                f"{n_classes}."
            )
        if k < 1 or decimation < 2 or not 0 <= dropout < 1:
            raise InvalidParameterError(
                f"RandLA-Net: k >= 1, decimation >= 2, 0 <= dropout < 1 (got {k}, {decimation}, "
                f"{dropout})."
            )
        if any(w % 4 for w in encoder_widths):
            raise InvalidParameterError(f"Encoder widths must be multiples of 4: {encoder_widths}.")
        network_class = layer_classes()["Network"]
        net = network_class(
            in_channels, n_classes, k, decimation, encoder_widths, stem_width, head_widths, dropout
        )
        net.architecture = cls.architecture
        net.config = {
            "in_channels": int(in_channels),
            "n_classes": int(n_classes),
            "k": int(k),
            "decimation": int(decimation),
            "encoder_widths": [int(w) for w in encoder_widths],
            "stem_width": int(stem_width),
            "head_widths": [int(w) for w in head_widths],
            "dropout": float(dropout),
        }
        n_layers = len(encoder_widths)

        def prepare_batch(
            points: Sequence[np.ndarray],
            features: Sequence[np.ndarray],
            labels: Sequence[np.ndarray] | None = None,
            *,
            rng: RandomLike = None,
        ) -> dict[str, Any]:
            """Tensors for ``forward`` from equal-sized crops (CPU neighbour search).

            ``points`` (N, 3) crop coordinates, ``features`` (N, in_channels),
            optional ``labels`` (N,) class indices. Each crop is randomly permuted
            (RandLA-Net's random sampling); ``order`` (B, N) maps the outputs back:
            output point ``j`` of crop ``b`` is input point ``order[b, j]``.
            """
            return _prepare(points, features, labels, k, decimation, n_layers, make_rng(rng))

        net.prepare_batch = prepare_batch
        return net


def _prepare(points, features, labels, k, decimation, n_layers, rng) -> dict[str, Any]:
    torch = _torch()
    sizes = {len(p) for p in points}
    if len(sizes) != 1:
        raise InvalidParameterError(
            f"Crops of one batch must have equal sizes, got {sorted(sizes)}."
        )
    orders = [rng.permutation(len(p)) for p in points]
    tables = [
        build_neighbour_tables(np.asarray(p, dtype=np.float32)[o], k, decimation, n_layers)
        for p, o in zip(points, orders, strict=True)
    ]

    def stack(key: str, level: int, dtype) -> Any:
        return torch.from_numpy(np.stack([t[key][level] for t in tables]).astype(dtype))

    batch: dict[str, Any] = {
        "features": torch.from_numpy(
            np.stack(
                [np.asarray(f, dtype=np.float32)[o] for f, o in zip(features, orders, strict=True)]
            )
        ),
        "xyz": [stack("xyz", level, np.float32) for level in range(n_layers)],
        "neighbours": [stack("neighbours", level, np.int64) for level in range(n_layers)],
        "pools": [stack("pools", level, np.int64) for level in range(n_layers)],
        "upsample": [stack("upsample", level, np.int64) for level in range(n_layers)],
        "order": torch.from_numpy(np.stack(orders).astype(np.int64)),
    }
    if labels is not None:
        batch["labels"] = torch.from_numpy(
            np.stack(
                [np.asarray(y, dtype=np.int64)[o] for y, o in zip(labels, orders, strict=True)]
            )
        )
    return batch


def batch_to(batch: dict[str, Any], device) -> dict[str, Any]:
    """The same batch with every tensor moved to ``device``."""
    moved: dict[str, Any] = {}
    for key, value in batch.items():
        moved[key] = [v.to(device) for v in value] if isinstance(value, list) else value.to(device)
    return moved
