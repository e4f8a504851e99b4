"""Damaged, hostile and foreign model checkpoints are refused before any network is built."""

from __future__ import annotations

import copy
import os
import pickle
import struct
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

from processing.cloud import PointCloud  # noqa: E402
from processing.errors import BuildScanError, InvalidParameterError, ScanReadError  # noqa: E402
from processing.semantic.checkpoint import (  # noqa: E402
    SHIPPED_WEIGHTS,
    ModelCard,
    build_network,
    card_digest,
    load_checkpoint,
    read_card,
    save_checkpoint,
    weights_digest,
)
from processing.semantic.classes import ClassTable  # noqa: E402
from processing.semantic.inference import InferenceParams, available_cores  # noqa: E402
from processing.semantic.pointnet2 import PointNet2  # noqa: E402
from processing.semantic.randlanet import RandLANet  # noqa: E402
from processing.semantic.train import TrainParams  # noqa: E402
from tests.app.cli_helpers import assert_one_line_error, run  # noqa: E402


def _small_randlanet():
    # Narrow widths keep the file small and the tests quick.
    return RandLANet(4, 2, encoder_widths=(8, 16), head_widths=(8,), stem_width=4).eval()


def _card(net) -> ModelCard:
    return ModelCard(
        architecture=net.architecture,
        config=net.config,
        classes=ClassTable.from_codes([2, 6]).to_card(),
        features=("xyz", "height"),
        voxel_size=0.1,
        crop_points=256,
        training={"data": "toy"},
    )


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    net = _small_randlanet()
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "small.pt", net, _card(net))


def _payload(path: Path) -> dict:
    return torch.load(path, weights_only=True)


def _write(path: Path, payload, **options) -> Path:
    torch.save(payload, path, **options)
    return path


# --- card validation before building -----------------------------------------------------------
def test_a_card_asking_for_a_huge_network_is_refused_without_building_it(saved, tmp_path):
    payload = _payload(saved)
    payload["card"]["config"]["encoder_widths"] = [24000, 24000]
    payload["card"].pop("checksum")
    with pytest.raises(ScanReadError, match=r"huge\.pt.*encoder_widths\[0\] is 24000"):
        load_checkpoint(_write(tmp_path / "huge.pt", payload))
    # In range entry by entry, but too many parameters all together: refused from the meta
    # network's count, before a single weight is allocated.
    payload["card"]["config"].update(encoder_widths=[2048] * 8, head_widths=[2048] * 8)
    with pytest.raises(ScanReadError, match=r"parameters, more than"):
        load_checkpoint(_write(tmp_path / "many.pt", payload))


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        (lambda p: p.pop("card"), "no 'card' entry"),
        (lambda p: p.pop("state_dict"), "no 'state_dict' entry"),
        (lambda p: p.update(extra=1), "unknown entry 'extra'"),
        (lambda p: p.update(card=5), "model card must be a table"),
        (lambda p: p.update(state_dict=[1, 2]), "weights must be a table of tensors"),
        (lambda p: p["card"]["config"].update(bogus=3), "setting 'bogus'"),
        (lambda p: p["card"]["config"].update(k="16"), "config.k must be a whole number"),
        (lambda p: p["card"]["config"].update(k=True), "config.k must be a whole number"),
        (lambda p: p["card"]["config"].update(k=10**9), "config.k is 1000000000"),
        (lambda p: p["card"]["config"].update(dropout=float("nan")), "config.dropout"),
        (lambda p: p["card"]["config"].update(encoder_widths=[10, 16]), "multiples of 4"),
        (lambda p: p["card"]["config"].pop("in_channels"), "lacks 'in_channels'"),
        (lambda p: p["card"]["config"].update(in_channels=8), "make 4 channels"),
        (lambda p: p["card"]["config"].update(n_classes=3), "has 2 classes"),
        (lambda p: p["card"].update(architecture="resnet"), "unknown architecture 'resnet'"),
        (lambda p: p["card"].update(architecture="pointnet2"), "pointnet2 network does not take"),
        (lambda p: p["card"].update(architecture=7), "unknown architecture 7"),
        (lambda p: p["card"].update(voxel_size="0.1"), "voxel_size must be a finite number"),
        (lambda p: p["card"].update(voxel_size=1e-300), "voxel_size is 1e-300"),
        (lambda p: p["card"].update(crop_points=10**12), "crop_points is 1000000000000"),
        (lambda p: p["card"].update(features="xyz"), "features must be a list"),
        (lambda p: p["card"].update(notes="x"), "unknown entry 'notes'"),
        (lambda p: p["card"]["classes"]["classes"][0].update(code="2"), "code must be a whole"),
        (lambda p: p["card"]["classes"]["classes"][0].update(colour=[1, 2]), "colour must be"),
        (lambda p: p["card"].update(training={"a": torch.zeros(2)}), "training.a holds a Tensor"),
        (lambda p: p["card"].update(checksum="abc"), "checksum must be sha256"),
    ],
)
def test_damaged_cards_and_payloads_are_refused_naming_file_and_entry(
    saved, tmp_path, change, fragment
):
    payload = _payload(saved)
    change(payload)
    path = _write(tmp_path / "bad.pt", payload)
    with pytest.raises(ScanReadError) as caught:
        load_checkpoint(path)
    assert str(path) in str(caught.value) and fragment in str(caught.value)


def test_deeply_nested_card_is_refused_not_a_recursion_error(saved, tmp_path):
    payload = _payload(saved)
    nested: list = []
    for _ in range(200):
        nested = [nested]
    payload["card"]["training"] = {"history": nested}
    payload["card"].pop("checksum")
    path = _write(tmp_path / "deep.pt", payload)
    with pytest.raises(ScanReadError, match="nests deeper"):
        read_card(path)


def test_weights_of_another_shape_or_name_are_refused_before_loading(saved, tmp_path):
    payload = _payload(saved)
    payload["card"].pop("checksum")
    name = "stem.linear.weight"
    payload["state_dict"][name] = torch.zeros(7, 7)
    with pytest.raises(ScanReadError, match=r"'stem\.linear\.weight' is torch\.float32 of shape"):
        load_checkpoint(_write(tmp_path / "shape.pt", payload))
    # A stride-0 view claims a huge shape with one stored value: refused by its shape.
    payload["state_dict"][name] = torch.zeros(1).expand(100_000, 100_000)
    with pytest.raises(ScanReadError, match="shape"):
        load_checkpoint(_write(tmp_path / "expanded.pt", payload))
    payload = _payload(saved)
    payload["card"].pop("checksum")
    payload["state_dict"]["extra.weight"] = torch.zeros(2)
    with pytest.raises(ScanReadError, match="'extra.weight'"):
        load_checkpoint(_write(tmp_path / "extra.pt", payload))
    del payload["state_dict"]["extra.weight"]
    del payload["state_dict"][name]
    with pytest.raises(ScanReadError, match="lack 'stem.linear.weight'"):
        load_checkpoint(_write(tmp_path / "missing.pt", payload))
    payload = _payload(saved)
    payload["card"].pop("checksum")
    payload["state_dict"][name] = torch.full_like(payload["state_dict"][name], float("nan"))
    with pytest.raises(ScanReadError, match="NaN or infinite"):
        load_checkpoint(_write(tmp_path / "nan.pt", payload))


def test_a_card_of_another_architecture_is_refused(tmp_path):
    net = PointNet2(4, 2)
    path = save_checkpoint(tmp_path / "pointnet2.pt", net, _card(net))
    payload = _payload(path)
    payload["card"]["architecture"] = "randlanet"
    with pytest.raises(ScanReadError, match="randlanet network does not take"):
        load_checkpoint(_write(tmp_path / "wrong.pt", payload))


def test_build_network_checks_the_config_first():
    with pytest.raises(InvalidParameterError, match="encoder_widths"):
        build_network("randlanet", {"in_channels": 4, "n_classes": 2, "encoder_widths": [10**6]})
    with pytest.raises(InvalidParameterError, match="unknown architecture"):
        build_network("resnet", {"in_channels": 4, "n_classes": 2})


# --- code in the file never runs ---------------------------------------------------------------
class _Payload:
    def __reduce__(self):
        return (os.system, (f"touch {_Payload.marker}",))


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_a_pickle_payload_never_runs(tmp_path, protocol):
    marker = tmp_path / "ran"
    _Payload.marker = marker
    evil = tmp_path / "evil.pt"
    # Both torch's archive and a bare pickle stream.
    torch.save({"format": "buildscan-semantic-1", "card": _Payload()}, evil)
    bare = tmp_path / "bare.pt"
    bare.write_bytes(pickle.dumps(_Payload(), protocol=protocol))
    for path in (evil, bare):
        with pytest.raises(ScanReadError, match="never loaded|not a BuildScan"):
            load_checkpoint(path)
    assert not marker.exists()


def test_weights_only_is_always_used():
    root = Path(__file__).resolve().parents[2]
    calls = [
        (path, line)
        for folder in ("processing", "app", "widgets", "benchmarks")
        for path in (root / folder).rglob("*.py")
        for line in path.read_text(encoding="utf-8").splitlines()
        if "torch.load(" in line and not line.lstrip().startswith(("#", "``", ">>>"))
    ]
    assert calls, "the checkpoint reader calls torch.load"
    assert all("weights_only=True" in line for _path, line in calls), calls


def test_other_pickle_protocols_load_without_a_warning(saved, tmp_path):
    path = _write(tmp_path / "proto3.pt", _payload(saved), pickle_protocol=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = load_checkpoint(path)
    assert model.card.table.codes == (2, 6)


# --- checksums ---------------------------------------------------------------------------------
def test_saved_cards_hold_checksums_that_verify(saved):
    payload = _payload(saved)
    checksum = payload["card"]["checksum"]
    assert checksum["algorithm"] == "sha256"
    assert checksum["weights"] == weights_digest(payload["state_dict"])
    assert checksum["card"] == card_digest(payload["card"])
    assert load_checkpoint(saved).card.checksum == checksum


def test_one_changed_weight_is_refused_as_damaged(saved, tmp_path):
    payload = _payload(saved)
    weight = payload["state_dict"]["classifier.weight"]
    weight.view(-1)[3] = float(np.nextafter(np.float32(weight.view(-1)[3]), np.float32(1)))
    path = _write(tmp_path / "changed.pt", payload)
    with pytest.raises(ScanReadError, match=r"changed\.pt.*do not match their checksum"):
        load_checkpoint(path)


def test_a_flipped_bit_in_the_file_is_refused(saved, tmp_path):
    data = bytearray(saved.read_bytes())
    with zipfile.ZipFile(saved) as archive:
        record = max(
            (i for i in archive.infolist() if "/data/" in i.filename and i.file_size > 64),
            key=lambda i: i.file_size,
        )
    name_length, extra_length = struct.unpack_from("<HH", data, record.header_offset + 26)
    start = record.header_offset + 30 + name_length + extra_length
    data[start + record.file_size // 2] ^= 0x04
    flipped = tmp_path / "flipped.pt"
    flipped.write_bytes(bytes(data))
    with pytest.raises(ScanReadError, match="checksum"):
        load_checkpoint(flipped)


def test_an_edited_card_is_refused(saved, tmp_path):
    payload = _payload(saved)
    payload["card"]["classes"]["classes"][1]["code"] = 7
    with pytest.raises(ScanReadError, match="model card does not match its checksum"):
        read_card(_write(tmp_path / "edited.pt", payload))


def test_checkpoints_without_checksum_still_load(saved, tmp_path):
    payload = _payload(saved)
    payload["card"].pop("checksum")
    model = load_checkpoint(_write(tmp_path / "old.pt", payload))
    assert model.card.checksum is None


@pytest.mark.parametrize("kind", sorted(SHIPPED_WEIGHTS))
def test_the_shipped_models_carry_checksums_that_verify(kind):
    payload = torch.load(SHIPPED_WEIGHTS[kind], weights_only=True)
    assert payload["card"]["checksum"]["weights"] == weights_digest(payload["state_dict"])
    assert payload["card"]["checksum"]["card"] == card_digest(payload["card"])
    card = read_card(SHIPPED_WEIGHTS[kind])
    assert card.training["history"] and card.metrics["overall_accuracy"] > 0.8


def test_saving_the_same_model_twice_gives_the_same_bytes(tmp_path):
    net = _small_randlanet()
    first = save_checkpoint(tmp_path / "a.pt", net, _card(net))
    second = save_checkpoint(tmp_path / "b.pt", net, _card(net))
    assert first.read_bytes() == second.read_bytes()


# --- property: any mutation of a valid card is refused cleanly or loads ------------------------
_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**13), max_value=10**13),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=5),
    st.lists(st.integers(min_value=-5, max_value=5000), max_size=9),
)
_KEYS = st.sampled_from(
    [
        ("config", "in_channels"),
        ("config", "n_classes"),
        ("config", "k"),
        ("config", "decimation"),
        ("config", "encoder_widths"),
        ("config", "stem_width"),
        ("config", "head_widths"),
        ("config", "dropout"),
        ("config", "unknown"),
        ("voxel_size",),
        ("crop_points",),
        ("features",),
        ("architecture",),
        ("classes",),
        ("training",),
        ("metrics",),
    ]
)


@settings(
    derandomize=True,
    deadline=None,
    max_examples=25,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(key=_KEYS, value=_VALUES)
def test_mutated_cards_are_refused_with_our_error_or_load(saved, tmp_path, key, value):
    payload = _payload(saved)
    payload["card"].pop("checksum")
    target = payload["card"]
    for part in key[:-1]:
        target = target[part]
    target[key[-1]] = copy.deepcopy(value)
    path = _write(tmp_path / "mutated.pt", payload)
    try:
        model = load_checkpoint(path)
    except BuildScanError as error:
        assert str(path) in str(error)
    else:
        assert sum(p.numel() for p in model.network.parameters()) < 20_000_000


# --- thread counts -----------------------------------------------------------------------------
def test_thread_counts_are_capped_at_the_machine_cores():
    assert InferenceParams(threads=100_000).threads == available_cores()
    assert TrainParams(threads=10**12).threads == available_cores()
    assert InferenceParams(threads=1).threads == 1
    with pytest.raises(InvalidParameterError):
        InferenceParams(threads=0)
    with pytest.raises(InvalidParameterError):
        InferenceParams(crop_points=10**12)
    with pytest.raises(InvalidParameterError):
        TrainParams(epochs=10**12)
    with pytest.raises(InvalidParameterError):
        TrainParams(learning_rate=float("inf"))
    with pytest.raises(InvalidParameterError):
        TrainParams(seed=-1)
    with pytest.raises(InvalidParameterError):
        TrainParams(voxel_size=float("nan"))


# --- the command line: one line, exit 2 ---------------------------------------------------------
@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        (lambda p: p.pop("card"), "no 'card' entry"),
        (lambda p: p.pop("state_dict"), "no 'state_dict' entry"),
        (lambda p: p["card"]["config"].update(bogus=3), "'bogus'"),
        (lambda p: p["card"].update(architecture="pointnet2"), "pointnet2"),
        (lambda p: p["card"].update(architecture="resnet"), "resnet"),
        (lambda p: p["card"]["config"].update(k="16"), "config.k"),
        (lambda p: p["card"]["config"].update(encoder_widths=[24000, 24000]), "24000"),
    ],
)
def test_classify_refuses_bad_checkpoints_in_one_line(capsys, saved, tmp_path, change, fragment):
    scan = tmp_path / "scan.npz"
    from processing.io import write_scan

    rng = np.random.default_rng(0)
    write_scan(PointCloud(rng.uniform(0, 5, (400, 3))), scan)
    payload = _payload(saved)
    change(payload)
    weights = _write(tmp_path / "bad.pt", payload)
    code, _out, err = run(capsys, "classify", scan, "--weights", weights, "--threads", "1")
    assert_one_line_error(code, err, "bad.pt", fragment)


def test_classify_checks_the_architecture_asked_for(capsys, tmp_path):
    net = PointNet2(4, 2)
    weights = save_checkpoint(tmp_path / "pointnet2.pt", net, _card(net))
    code, _out, err = run(
        capsys, "classify", tmp_path / "none.ply", "--model", "randlanet", "--weights", weights
    )
    assert_one_line_error(code, err, "pointnet2")


def test_classify_prints_no_torch_warning(capsys, saved, tmp_path):
    from processing.io import write_scan

    rng = np.random.default_rng(0)
    scan = write_scan(PointCloud(rng.uniform(0, 5, (400, 3))), tmp_path / "scan.npz")
    weights = _write(tmp_path / "proto3.pt", _payload(saved), pickle_protocol=3)
    code, _out, err = run(capsys, "classify", scan, "--weights", weights, "--threads", "1")
    assert code == 0 and err == ""


def test_a_file_larger_than_any_accepted_network_is_not_read(saved, monkeypatch):
    from processing.semantic import checkpoint

    monkeypatch.setattr(checkpoint, "MAX_CHECKPOINT_BYTES", 1000)
    with pytest.raises(ScanReadError, match="more than a checkpoint of the largest network"):
        load_checkpoint(saved)
