"""The fuzz campaign's harness itself (benchmarks/fuzz_campaign.py): its mutators, its
checks on made-up and real runs, and a five-case campaign that must complete."""

from __future__ import annotations

import io
import json
import pickle
import random
import struct
import textwrap
from pathlib import Path

import numpy as np
import pytest

from benchmarks import fuzz_campaign
from benchmarks.fuzz import mutations as mut
from benchmarks.fuzz.checks import Case, Limits, Observation, evaluate, run_case, snapshot
from processing.cloud import PointCloud
from processing.io import write_scan
from processing.io.lzf import lzf_decompress


# --- mutators ------------------------------------------------------------------------------------
def test_truncate_gives_a_strict_prefix():
    data = bytes(range(256)) * 4
    for seed in range(20):
        cut, detail = mut.truncate(data, random.Random(seed), header_bytes=100)
        assert len(cut) < len(data) and data.startswith(cut)
        assert str(len(cut)) in detail


def test_truncate_mid_number_cuts_between_two_digits():
    data = b"".join(f"{i}.12345 {i}.5 2.25\n".encode() for i in range(50))
    cut, _ = mut.truncate_mid_number(data, random.Random(1))
    assert cut[-1:].isdigit() and data[len(cut) : len(cut) + 1].isdigit()


def test_flip_bits_flips_exactly_that_many_bits_inside_the_window():
    data = bytes(4096)
    flipped, _ = mut.flip_bits(data, random.Random(3), 17, within=64)
    assert sum(bin(b).count("1") for b in flipped) == 17
    assert flipped[64:] == data[64:]


def test_las_header_fields_are_written_where_readers_look(tmp_path):
    path = write_scan(PointCloud(np.random.default_rng(0).normal(size=(50, 3))), tmp_path / "a.las")
    data = path.read_bytes()
    assert (
        mut.las_field(data, "legacy_point_count") == 50 or mut.las_field(data, "point_count") == 50
    )
    bombed = mut.las_set(data, "vlr_count", 2**40)  # clamped to the uint32 field
    assert mut.las_field(bombed, "vlr_count") == 2**32 - 1 and len(bombed) == len(data)
    assert mut.las_one_byte(data, 100, 0xFF)[100] == 0xFF
    nan_scale = mut.las_set(data, "x_scale", float("nan"))
    assert np.isnan(struct.unpack_from("<d", nan_scale, 131)[0])


def test_ply_and_pcd_header_edits_leave_the_body_alone():
    ply = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n2\n"
    edited = mut.ply_set_count(ply, "vertex", -5)
    assert b"element vertex -5\n" in edited and edited.endswith(b"end_header\n1\n2\n")
    pcd = b"VERSION 0.7\nFIELDS x\nPOINTS 2\nDATA binary\n\x00\x01\x02"
    assert mut.pcd_header_end(pcd) == pcd.index(b"\x00")
    edited = mut.pcd_set(pcd, "DATA", "binary_compressed")
    assert b"DATA binary_compressed\n\x00\x01\x02" in edited
    sized = mut.pcd_compressed_sizes(pcd + bytes(8), 5, 2**32 - 1)
    assert struct.unpack_from("<II", sized, mut.pcd_header_end(pcd)) == (5, 2**32 - 1)


def test_npy_rewrite_changes_only_the_header():
    buffer = io.BytesIO()
    np.save(buffer, np.arange(6.0).reshape(2, 3))
    data = buffer.getvalue()
    bombed = mut.npy_rewrite(data, shape=(10**12, 3))
    header, _start, body = mut.npy_header(bombed)
    assert header["shape"] == (10**12, 3) and body % 64 == 0
    assert bombed[body:] == data[mut.npy_header(data)[2] :]


def test_lzf_literal_stream_decodes_with_buildscans_decoder():
    raw = bytes(random.Random(5).randrange(256) for _ in range(1000))
    assert lzf_decompress(mut.lzf_literal(raw), len(raw)) == raw


def test_text_nonfinite_replaces_one_number():
    data = b"1.5 2.5 3.5\n4.5 5.5 6.5\n"
    poisoned, detail = mut.text_nonfinite(data, random.Random(0), b"nan")
    assert poisoned.count(b"nan") == 1 and len(poisoned.split()) == 6 and "nan" in detail


def test_las_14_only_bombs_are_kept_off_older_headers():
    from benchmarks.fuzz.cases import _bombs

    old = [label for label, _ in _bombs("scan.las")]
    new = [label for label, _ in _bombs("scan14.las")]
    assert not any("EVLR" in label for label in old) and any("EVLR" in label for label in new)
    assert "VLR count byte at offset 100 = 0xff" in old


def test_runs_are_shared_over_the_areas_and_interleaved():
    from benchmarks.fuzz.cases import AREAS, allocate, interleave

    shares = allocate(1500, list(AREAS))
    assert sum(shares.values()) == 1500 and min(shares.values()) >= 1
    assert allocate(3, ["readers", "params"]) == {"readers": 2, "params": 1}
    assert sum(allocate(5, list(AREAS)).values()) == 5
    groups = [[_case(area=a) for _ in range(n)] for a, n in (("a", 3), ("b", 1))]
    assert [c.area for c in interleave(groups)] == ["a", "b", "a", "a"]


# --- checks on made-up observations -------------------------------------------------------------
def _case(**kw) -> Case:
    return Case(
        area=kw.pop("area", "t"),
        name="t",
        argv=kw.pop("argv", ["info", "x"]),
        prepare=lambda f: None,
        **kw,
    )


LIMITS = Limits(timeout=10, memory_mb=100)


def test_a_clean_refusal_and_a_clean_success_pass():
    assert evaluate(_case(), Observation(2, stderr="buildscan: error: bad file.\n"), LIMITS) == []
    assert evaluate(_case(argv=["info", "x", "--json"]), Observation(0, stdout="{}"), LIMITS) == []


@pytest.mark.parametrize(
    ("seen", "expected"),
    [
        (Observation(1, stderr="Traceback (most recent call last):\n  x\nValueError\n"),
         ["exit 1", "traceback", "3 lines"]),
        (Observation(0, stderr="RuntimeWarning: overflow\n"), ["stderr"]),
        (Observation(-11), ["SIGSEGV"]),
        (Observation(None, timed_out=True), ["hang"]),
        (Observation(2, stderr="e\n", peak_mb=500), ["peak memory"]),
        (Observation(2, stderr="e\n", before={"a": ("file", "1")}, after={"a": ("file", "2")}),
         ["input a was changed"]),
        (Observation(2, stderr="e\n", before={"a": ("file", "1")}, after={}),
         ["input a was deleted"]),
        (Observation(2, stderr="e\n", after={".out.laz.x1.laz": ("file", "1")}),
         ["hidden temporary"]),
        (Observation(2, stderr="e\n", leaked=2), ["still alive"]),
    ],
)  # fmt: skip
def test_each_broken_contract_is_a_failure(seen, expected):
    failures = " | ".join(evaluate(_case(), seen, LIMITS))
    for word in expected:
        assert word in failures


def test_expectations_and_signals():
    refuse = _case(expect_exit=frozenset({2}))
    assert "expected [2]" in " ".join(evaluate(refuse, Observation(0), LIMITS))
    interrupted = _case(signal="INT")
    ok = Observation(130, stderr="buildscan: error: interrupted.\n", signal_sent=True)
    assert evaluate(interrupted, ok, LIMITS) == []
    assert evaluate(interrupted, Observation(130, stderr="x\n"), LIMITS)  # 130 without a signal
    killed = _case(signal="KILL")
    leftover = Observation(-9, signal_sent=True, after={".o.laz.1.laz": ("file", "1")})
    assert evaluate(killed, leftover, LIMITS) == []  # a killed process cannot clean up
    leftover.stale_after_rerun = [".o.laz.1.laz"]
    assert "still there after the next run" in " ".join(evaluate(killed, leftover, LIMITS))


def test_the_pickle_payload_is_armed(tmp_path, monkeypatch):
    # The weights area proves refusal by a marker file: unpickling must really create it.
    from benchmarks.fuzz.cases import _MARKER, _Payload

    monkeypatch.chdir(tmp_path)
    pickle.loads(pickle.dumps(_Payload()))
    assert (tmp_path / _MARKER).exists()


def test_snapshot_sees_links_and_content(tmp_path):
    (tmp_path / "a").write_bytes(b"1")
    (tmp_path / "b").symlink_to("a")
    first = snapshot(tmp_path)
    assert first["b"] == ("link", "a") and first["a"][0] == "file"
    (tmp_path / "a").write_bytes(b"2")
    assert snapshot(tmp_path)["a"] != first["a"]


# --- checks on real runs --------------------------------------------------------------------------
def _driver(code: str) -> list[str]:
    return ["-c", textwrap.dedent(code)]


def test_a_run_that_damages_its_input_and_leaves_a_temporary_is_caught(tmp_path):
    def prepare(folder: Path) -> None:
        (folder / "input.txt").write_text("original")

    case = Case(
        area="t",
        name="bad writer",
        program="python",
        argv=_driver("""
            open("input.txt", "w").write("overwritten")
            open(".out.txt.tmp1", "w").write("half")
            block = bytearray(150 * 1024 * 1024)
            import time; time.sleep(0.5)
        """),
        prepare=prepare,
    )
    seen, failures = run_case(case, tmp_path / "case", Limits(timeout=30, memory_mb=100))
    text = " | ".join(failures)
    assert seen.exit_code == 0
    assert "input input.txt was changed" in text
    assert "hidden temporary file(s): .out.txt.tmp1" in text
    assert seen.peak_mb > 120 and "peak memory" in text


def test_a_hang_is_killed_and_reported(tmp_path):
    case = Case(area="t", name="hang", program="python", argv=_driver("import time; time.sleep(60)"),
                prepare=lambda f: None)  # fmt: skip
    seen, failures = run_case(case, tmp_path / "case", Limits(timeout=1.5))
    assert seen.timed_out and seen.seconds < 15
    assert any(f.startswith("hang") for f in failures)


def test_a_signal_lands_while_the_temporary_exists(tmp_path):
    # No handler: SIGTERM kills the process, which the check reports.
    case = Case(
        area="t",
        name="term",
        program="python",
        argv=_driver("""
            import time
            open(".out.txt.tmp", "w").write("x")
            time.sleep(30)
        """),
        prepare=lambda f: None,
        signal="TERM",
        watch="out.txt",
    )
    seen, failures = run_case(case, tmp_path / "case", Limits(timeout=20))
    assert seen.signal_sent and seen.exit_code == -15 and seen.seconds < 15
    assert "died of SIGTERM" in " ".join(failures)


# --- a tiny campaign -----------------------------------------------------------------------------
def test_a_five_case_campaign_completes_and_is_deterministic(tmp_path, capsys):
    work, report = tmp_path / "work", tmp_path / "report.json"
    args = ["--runs", "5", "--only", "readers", "--seed", "4", "--workdir", str(work)]
    code = fuzz_campaign.main([*args, "--out", str(report), "--timeout", "60"])
    printed = capsys.readouterr().out
    data = json.loads(report.read_text())
    assert len(data["cases"]) == 5 and {c["area"] for c in data["cases"]} == {"readers"}
    assert all(c["command"].startswith("main.py ") and c["exit"] is not None for c in data["cases"])
    summary = f"{data['passed']} passed, {data['failed']} failed"
    assert summary in printed.splitlines()
    assert code == (1 if data["failed"] else 0)
    # The same seed draws the same cases; another seed draws others.
    fuzz_campaign.main([*args, "--list"])
    first = capsys.readouterr().out
    fuzz_campaign.main([*args, "--list"])
    assert capsys.readouterr().out == first
    fuzz_campaign.main([*args[:5], "5", "--workdir", str(work), "--list"])
    assert capsys.readouterr().out != first
