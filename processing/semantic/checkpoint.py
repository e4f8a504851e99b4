"""Semantic-segmentation checkpoints: the weights plus a model card.

A checkpoint is one ``torch.save`` file holding only plain data (dicts, lists,
strings, numbers, tensors), so it loads with ``torch.load(..., weights_only=True)``
and never runs code from the file:

``format``      :data:`CHECKPOINT_FORMAT`
``card``        the model card (:class:`ModelCard` as JSON-able primitives)
``state_dict``  the network weights

The card says what the model is (architecture and its constructor arguments),
what it predicts (the class table: training index, LAS code, name, colour),
what it reads (input features, voxel size, crop size), how it was trained (data,
the exact command, epochs, seconds) and how well it did (validation metrics).

Examples
--------
>>> card = ModelCard.from_dict(ModelCard(
...     architecture="randlanet", config={"in_channels": 4, "n_classes": 2},
...     classes={"table": "custom", "classes": [
...         {"index": 0, "code": 2, "name": "Ground", "colour": [200, 200, 100]},
...         {"index": 1, "code": 6, "name": "Building", "colour": [220, 60, 50]}]},
...     features=("xyz", "height")).to_dict())
>>> card.table.codes, card.features
((2, 6), ('xyz', 'height'))
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from processing.errors import InvalidParameterError, ScanReadError, ScanWriteError
from processing.semantic.classes import ClassTable
from processing.semantic.features import FeatureSpec

CHECKPOINT_FORMAT = "buildscan-semantic-1"
ARCHITECTURES = ("randlanet", "pointnet2")
#: Where the shipped weights live (resources/models/ of the repository).
MODELS_FOLDER = Path(__file__).resolve().parents[2] / "resources" / "models"
SHIPPED_WEIGHTS = {
    "site": MODELS_FOLDER / "site_randlanet.pt",
    "facade": MODELS_FOLDER / "facade_randlanet.pt",
}
#: Defaults a card falls back to (the shipped models were trained with these).
DEFAULT_VOXEL = 0.05
DEFAULT_CROP = 16384


def _plain(value: Any) -> Any:
    """JSON-able primitives only (tuples to lists, numpy scalars to numbers, NaN to None)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if hasattr(value, "item") and not hasattr(value, "__len__"):
        value = value.item()
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if hasattr(value, "tolist"):
        return _plain(value.tolist())
    return str(value)


@dataclass(frozen=True)
class ModelCard:
    """What a trained model is, predicts, reads, came from and achieved.

    Parameters
    ----------
    architecture
        ``"randlanet"`` or ``"pointnet2"``.
    config
        The network's constructor arguments (``net.config``).
    classes
        The class table as :meth:`ClassTable.to_card` writes it.
    features
        Input feature names, ``xyz`` first (:class:`FeatureSpec`).
    voxel_size
        Voxel grid (m) the clouds are reduced to before the network (0: none).
    crop_points
        Points per training crop.
    training
        Free-form JSON-able description: data, command, epochs, seconds, history.
    metrics
        Validation metrics (:meth:`LabelComparison.to_dict` plus extras).
    """

    architecture: str
    config: Mapping[str, Any]
    classes: Mapping[str, Any]
    features: tuple[str, ...] = ("xyz",)
    voxel_size: float = DEFAULT_VOXEL
    crop_points: int = DEFAULT_CROP
    training: Mapping[str, Any] = field(default_factory=dict)
    metrics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise InvalidParameterError(
                f"Unknown architecture '{self.architecture}'; known: {', '.join(ARCHITECTURES)}."
            )
        object.__setattr__(self, "features", FeatureSpec(tuple(self.features)).names)
        object.__setattr__(self, "config", _plain(self.config))
        object.__setattr__(self, "classes", _plain(self.classes))
        object.__setattr__(self, "training", _plain(self.training))
        object.__setattr__(self, "metrics", _plain(self.metrics))
        if self.voxel_size < 0 or self.crop_points < 1:
            raise InvalidParameterError("A model card needs voxel_size >= 0 and crop_points >= 1.")
        ClassTable.from_card(self.classes)  # validates the table

    @property
    def table(self) -> ClassTable:
        return ClassTable.from_card(self.classes)

    @property
    def feature_spec(self) -> FeatureSpec:
        return FeatureSpec(self.features)

    def to_dict(self) -> dict[str, Any]:
        return {
            "architecture": self.architecture,
            "config": dict(self.config),
            "classes": dict(self.classes),
            "features": list(self.features),
            "voxel_size": float(self.voxel_size),
            "crop_points": int(self.crop_points),
            "training": dict(self.training),
            "metrics": dict(self.metrics),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ModelCard:
        try:
            return cls(
                architecture=str(data["architecture"]),
                config=dict(data["config"]),
                classes=dict(data["classes"]),
                features=tuple(data.get("features", ("xyz",))),
                voxel_size=float(data.get("voxel_size", DEFAULT_VOXEL)),
                crop_points=int(data.get("crop_points", DEFAULT_CROP)),
                training=dict(data.get("training", {})),
                metrics=dict(data.get("metrics", {})),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise InvalidParameterError(
                f"The model card is incomplete or damaged: {error}."
            ) from None


@dataclass(frozen=True, eq=False)
class SemanticModel:
    """A network ready to run (eval mode) with its card; ``source`` is the file it came from."""

    network: Any
    card: ModelCard
    source: Path | None = None

    @property
    def table(self) -> ClassTable:
        return self.card.table

    @property
    def architecture(self) -> str:
        return self.card.architecture


def build_network(architecture: str, config: Mapping[str, Any]):
    """A fresh torch module of ``architecture`` from its ``config`` (constructor arguments)."""
    config = dict(config)
    try:
        in_channels = int(config.pop("in_channels"))
        n_classes = int(config.pop("n_classes"))
    except KeyError as error:
        raise InvalidParameterError(f"The network configuration lacks {error}.") from None
    if architecture == "randlanet":
        from processing.semantic.randlanet import RandLANet

        return RandLANet(in_channels, n_classes, **config)
    if architecture == "pointnet2":
        from processing.semantic.pointnet2 import PointNet2

        return PointNet2(in_channels, n_classes, **config)
    raise InvalidParameterError(
        f"Unknown architecture '{architecture}'; known: {', '.join(ARCHITECTURES)}."
    )


def save_checkpoint(path: str | Path, network, card: ModelCard) -> Path:
    """Write weights + card to ``path`` atomically (the old file survives a failure)."""
    import torch

    from processing.atomic import atomic_output

    target = Path(path)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "card": card.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in network.state_dict().items()},
    }
    with atomic_output(target) as temporary:
        try:
            torch.save(payload, temporary)
        except OSError as error:
            raise ScanWriteError(
                target, f"the checkpoint could not be written ({error})."
            ) from error
    return target


def read_card(path: str | Path) -> ModelCard:
    """The model card of a checkpoint, without building the network."""
    return _read_payload(Path(path))[0]


def _read_payload(path: Path) -> tuple[ModelCard, dict]:
    import pickle

    import torch

    if not path.is_file():
        raise ScanReadError(path, "no such checkpoint file.")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as error:
        raise ScanReadError(
            path, f"this is not a BuildScan model checkpoint (or it is damaged): {error}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ScanReadError(path, f"this is not a {CHECKPOINT_FORMAT} checkpoint.")
    try:
        card = ModelCard.from_dict(payload["card"])
    except InvalidParameterError as error:
        raise ScanReadError(path, str(error)) from None
    return card, payload["state_dict"]


def load_checkpoint(path: str | Path, device: str = "cpu") -> SemanticModel:
    """The model saved at ``path``, in eval mode on ``device`` (loaded with weights_only=True)."""
    target = Path(path)
    card, state = _read_payload(target)
    network = build_network(card.architecture, card.config)
    try:
        network.load_state_dict(state)
    except RuntimeError as error:
        raise ScanReadError(target, f"the weights do not fit the card's network: {error}") from None
    network.to(device).eval()
    return SemanticModel(network, card, target)


def shipped_weights(kind: str = "site") -> Path:
    """Path of the shipped RandLA-Net for ``"site"`` or ``"facade"`` classes."""
    try:
        return SHIPPED_WEIGHTS[kind]
    except KeyError:
        raise InvalidParameterError(
            f"No shipped model for '{kind}'; choose one of {', '.join(SHIPPED_WEIGHTS)}."
        ) from None


def resolve_model(model: SemanticModel | str | Path, device: str = "cpu") -> SemanticModel:
    """A :class:`SemanticModel` from a loaded model, a checkpoint path or a shipped kind name."""
    if isinstance(model, SemanticModel):
        return model
    if isinstance(model, str) and model in SHIPPED_WEIGHTS:
        return load_checkpoint(SHIPPED_WEIGHTS[model], device)
    return load_checkpoint(Path(model), device)
