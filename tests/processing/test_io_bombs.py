"""Damaged headers are refused from the file's size before anything is allocated.

Each case is one byte range of a valid file overwritten the way a fuzzer (or a
broken copy) does it; the reader must answer with one ScanReadError naming
the field, fast and without allocating what the header declares.
"""

from __future__ import annotations

import struct
import subprocess
import sys
import time
import tracemalloc
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from processing.cloud import PointCloud
from processing.errors import ScanReadError
from processing.io import read_scan, write_scan
from processing.io.las import check_las_header
from tests.app.cli_helpers import assert_one_line_error, run
from tests.conftest import REPO
from tests.processing.e57_pages import with_xml

#: Python-side allocations (numpy reports its arrays to tracemalloc) a refusal may cost.
REFUSAL_MEMORY = 32 * 2**20


def refused(path: Path, *fragments: str) -> ScanReadError:
    """read_scan refuses the file within a second and a few MB, naming every fragment."""
    tracemalloc.start()
    start = time.perf_counter()
    try:
        with pytest.raises(ScanReadError) as caught:
            read_scan(path)
        elapsed = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    message = str(caught.value)
    assert path.name in message
    for fragment in fragments:
        assert fragment in message, message
    assert elapsed < 1.0, f"{elapsed:.1f} s to refuse {path.name}"
    assert peak < REFUSAL_MEMORY, f"{peak / 2**20:.0f} MB allocated to refuse {path.name}"
    return caught.value


def small_cloud(n: int = 200, classes: bool = False) -> PointCloud:
    rng = np.random.default_rng(4)
    fields = {"intensity": rng.uniform(0, 1000, n).astype(np.float32)}
    if classes:
        fields["classification"] = rng.integers(0, 64, n).astype(np.uint8)  # > 31: LAS 1.4
    return PointCloud.from_global(rng.uniform(0, 20, (n, 3)) + [1000.0, 2000.0, 30.0], fields)


def patched(source: Path, target: Path, offset: int, fmt: str, *values) -> Path:
    data = bytearray(source.read_bytes())
    struct.pack_into(fmt, data, offset, *values)
    target.write_bytes(bytes(data))
    return target


@pytest.fixture(scope="module")
def las_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("las")
    return {
        "las": write_scan(small_cloud(), folder / "base.las"),
        "laz": write_scan(small_cloud(), folder / "base.laz"),
        "las14": write_scan(small_cloud(classes=True), folder / "base14.las"),
    }


# --- LAS / LAZ ---------------------------------------------------------------------------


def test_one_byte_in_the_vlr_count_is_refused_at_once_by_the_cli(las_files, tmp_path, capsys):
    data = bytearray(las_files["las"].read_bytes())
    data[103] = 0x7F  # the high byte of "number of variable length records"
    path = tmp_path / "vlrs.las"
    path.write_bytes(bytes(data))
    start = time.perf_counter()
    code, _, err = run(capsys, "info", path)
    assert time.perf_counter() - start < 2.0
    assert_one_line_error(code, err, "vlrs.las", "variable-length records")
    refused(path, "2,130,706,4")


@pytest.mark.parametrize(
    ("offset", "fmt", "value", "fragment"),
    [
        (131, "<d", float("nan"), "x scale factor is nan"),
        (139, "<d", 0.0, "y scale factor is 0.0"),
        (147, "<d", float("inf"), "z scale factor is inf"),
        (155, "<d", float("nan"), "x offset is nan"),
        (96, "<I", 2**32 - 1, "offset to the point data"),
        (94, "<H", 100, "header size"),
        (104, "<B", 42, "point data format 42"),
        (105, "<H", 4, "record length is 4 bytes"),
        (107, "<I", 10**9, "1,000,000,000 points"),
        (24, "<B", 7, "version 7."),
    ],
)
def test_las_header_fields_are_checked_against_the_file(las_files, tmp_path, offset, fmt, value,
                                                       fragment):  # fmt: skip
    path = patched(las_files["las"], tmp_path / "bad.las", offset, fmt, value)
    refused(path, fragment)
    with pytest.raises(ScanReadError, match="bad.las"):
        check_las_header(path)  # the same check the streaming import uses


def test_check_las_header_returns_the_declared_point_count(las_files):
    assert check_las_header(las_files["las"]) == 200
    assert check_las_header(las_files["laz"]) == 200
    assert check_las_header(las_files["las14"]) == 200


@pytest.mark.parametrize(
    ("name", "count"),
    [("pdal/sample_c.las", 14_408), ("pdal/autzen_trim.laz", 110_000),
     ("pdal/las_with_several_extra_byte_bloc.laz", 697_721), ("pdal/lone-star.laz", 518_862),
     ("usgs-nebraska/file_with_both_wkt_and_geotiff_vlrs.las", 25_408)],
)  # fmt: skip
def test_real_files_pass_the_header_check(shared_data, name, count):
    assert check_las_header(shared_data / name) == count


def test_las14_evlr_count_and_length_are_checked(las_files, tmp_path):
    source = las_files["las14"]
    size = source.stat().st_size
    # Start of the first EVLR at the end of the file, then a count of 4 billion.
    path = patched(source, tmp_path / "evlrs.las", 235, "<QI", size, 2**32 - 1)
    refused(path, "extended VLRs")
    # One EVLR after the points declaring 2**60 bytes (laspy would read() that many).
    data = bytearray(source.read_bytes()) + bytes(60)
    struct.pack_into("<QI", data, 235, size, 1)
    struct.pack_into("<Q", data, size + 20, 2**60)
    path.write_bytes(bytes(data))
    refused(path, "extended VLR 1 of 1", "past the end")


def _laz_layout(path: Path) -> tuple[int, int, int]:
    """(offset of the LASzip record's data, offset to the points, chunk table offset)."""
    data = path.read_bytes()
    header_size, point_offset = struct.unpack_from("<HI", data, 94)
    assert data[header_size + 2 : header_size + 16] == b"laszip encoded"
    (table,) = struct.unpack_from("<q", data, point_offset)
    return header_size + 54, point_offset, table


def test_laz_chunk_table_that_lazrs_would_allocate_is_refused(las_files, tmp_path):
    source = las_files["laz"]
    laszip, _, table = _laz_layout(source)
    # lazrs allocates the declared table (and a chunk's records) in one go; a failed
    # allocation aborts the whole process, so these must never reach it.
    path = patched(source, tmp_path / "chunks.laz", table + 4, "<I", 2**32 - 1)
    refused(path, "LAZ chunk table", "4,294,967,295 chunks")
    path = patched(source, tmp_path / "chunk_size.laz", laszip + 12, "<I", 0x7F7F7F7F)
    refused(path, "LAZ chunk table", "2,139,062,143 points")
    path = patched(source, tmp_path / "table_offset.laz", _laz_layout(source)[1], "<q", 2**40)
    refused(path, "LAZ chunk table", "offset")
    path = patched(source, tmp_path / "count.laz", 107, "<I", 10**9)
    refused(path, "1,000,000,000 points")


def test_laszip_items_must_make_up_the_point_record(las_files, tmp_path):
    laszip, _, _ = _laz_layout(las_files["laz"])
    # No items: lazrs divided by the item size and panicked (a BaseException, past every
    # `except Exception`).
    path = patched(las_files["laz"], tmp_path / "no_items.laz", laszip + 32, "<H", 0)
    refused(path, "points of 0 bytes (0 items)", "record length is 28")
    path = patched(las_files["laz"], tmp_path / "item_size.laz", laszip + 36, "<H", 99)
    refused(path, "LASzip record describes points of")


def test_a_decoder_panic_becomes_a_scan_read_error(las_files, tmp_path, monkeypatch):
    import laspy

    class PanicException(BaseException):  # what pyo3 raises for a Rust panic
        pass

    def panicking_chunks(self, size):
        raise PanicException("attempt to calculate the remainder with a divisor of zero")

    monkeypatch.setattr(laspy.LasReader, "chunk_iterator", panicking_chunks)
    refused(las_files["laz"], "LAZ decoder failed on damaged point data", "divisor of zero")


def test_laz_allocation_bombs_do_not_abort_the_cli_process(las_files, tmp_path):
    # A separate process: before the check, lazrs aborted the interpreter (SIGABRT).
    source = las_files["laz"]
    laszip, _, table = _laz_layout(source)
    paths = [
        patched(source, tmp_path / "abort_chunks.laz", table + 4, "<I", 2**32 - 1),
        patched(source, tmp_path / "abort_chunk_size.laz", laszip + 12, "<I", 0x7F7F7F7F),
    ]
    script = (
        "import sys\nfrom app import cli\n"
        "print([cli.main(['info', name]) for name in sys.argv[1:]])\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script, *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[2, 2]"
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 2 and all(p.name in line for p, line in zip(paths, lines, strict=True))


def test_uncompressed_las_cut_short_is_refused_before_laspy(las_files, tmp_path):
    path = tmp_path / "cut.las"
    path.write_bytes(las_files["las"].read_bytes()[:-100])
    refused(path, "truncated", "200 points")


# --- PCD ---------------------------------------------------------------------------------


def _pcd(points: str, kind: str, width: str | None = None) -> bytes:
    return (
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {width or points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\n"
        f"DATA {kind}\n"
    ).encode()


def test_pcd_compressed_header_declaring_4_gb_is_refused_before_allocating(tmp_path):
    n = (2**32 - 1) // 12
    path = tmp_path / "huge.pcd"
    path.write_bytes(
        _pcd(str(n), "binary_compressed") + struct.pack("<II", 100, n * 12) + bytes(100)
    )
    refused(path, "100 compressed bytes cannot expand", f"{n * 12:,}")


@pytest.mark.parametrize("kind", ["ascii", "binary"])
def test_negative_pcd_counts_are_refused(tmp_path, kind):
    body = b"1 2 3\n4 5 6\n" if kind == "ascii" else np.arange(6, dtype="<f4").tobytes()
    path = tmp_path / f"negative_{kind}.pcd"
    path.write_bytes(_pcd("-5", kind, width="2") + body)
    refused(path, "POINTS is negative (-5)")
    path.write_bytes(_pcd("2", kind, width="-1") + body)
    refused(path, "WIDTH is negative (-1)")


def test_pcd_points_must_agree_with_width_times_height(tmp_path):
    path = tmp_path / "disagree.pcd"
    path.write_bytes(_pcd("1", "ascii", width="2") + b"1 2 3\n4 5 6\n")
    refused(path, "POINTS 1", "WIDTH x HEIGHT")


def test_huge_pcd_counts_fail_fast(tmp_path):
    for kind in ("ascii", "binary", "binary_compressed"):
        path = tmp_path / f"huge_{kind}.pcd"
        path.write_bytes(_pcd(str(10**12), kind) + b"1 2 3\n" + bytes(64))
        refused(path)


# --- PLY ---------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_negative_ply_counts_are_refused(tmp_path, fmt):
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex -5\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n"
    ).encode()
    body = b"1 2 3\n4 5 6\n" if fmt == "ascii" else np.arange(6, dtype="<f4").tobytes()
    path = tmp_path / "negative.ply"
    path.write_bytes(header + body)
    refused(path, "'vertex' has a negative count (-5)")


def test_huge_ply_counts_fail_fast(tmp_path):
    for fmt in ("ascii", "binary_little_endian"):
        path = tmp_path / f"huge_{fmt}.ply"
        path.write_bytes(
            f"ply\nformat {fmt} 1.0\nelement vertex {10**12}\nproperty float x\n"
            "property float y\nproperty float z\nend_header\n1 2 3\n".encode()
        )
        refused(path, "truncated")


# --- NPY / NPZ ---------------------------------------------------------------------------


def _npz_of_zeros(path: Path, rows: int) -> Path:
    """An NPZ whose 'points' are ``rows`` x 3 zeros, deflated (about 200-fold at level 1)."""
    with (
        zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as archive,
        archive.open("points.npy", "w", force_zip64=True) as member,
    ):
        header = {"descr": "<f8", "fortran_order": False, "shape": (rows, 3)}
        np.lib.format.write_array_header_1_0(member, header)
        block = bytes(2**22)
        left = rows * 24
        while left:
            member.write(block[: min(left, len(block))])
            left -= min(left, len(block))
    return path


def test_npz_bomb_is_refused_from_its_directory(tmp_path):
    path = _npz_of_zeros(tmp_path / "bomb.npz", 11_500_000)  # 276 MB in about 1.2 MB
    assert path.stat().st_size < 2 * 2**20
    refused(path, "276,000,128 bytes", "compression", "100-fold")


def test_well_compressed_small_npz_still_reads(tmp_path):
    path = _npz_of_zeros(tmp_path / "zeros.npz", 100_000)  # 2.4 MB: below the size limit
    assert len(read_scan(path)) == 100_000


def _declare_more_rows(data: bytes) -> bytes:
    """The same bytes with the .npy header saying (9999, 3) instead of (10, 3), same length."""
    assert b"'shape': (10, 3), }  " in data  # numpy pads the header with spaces
    return data.replace(b"'shape': (10, 3), }  ", b"'shape': (9999, 3), }", 1)


def test_npz_member_header_must_match_its_size(tmp_path):
    member = tmp_path / "points.npy"
    np.save(member, np.zeros((10, 3)))
    path = tmp_path / "lying.npz"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("points.npy", _declare_more_rows(member.read_bytes()))
    refused(path, "'points' declares shape (9999, 3)", "239,976 bytes")


def test_npy_header_must_match_the_file_size(tmp_path):
    path = tmp_path / "cut.npy"
    np.save(path, np.zeros((1000, 3)))
    path.write_bytes(path.read_bytes()[:-8])
    refused(path, "truncated", "(1000, 3)", "24,000 bytes")
    np.save(path, np.zeros((10, 3)))
    path.write_bytes(_declare_more_rows(path.read_bytes()))
    refused(path, "truncated", "(9999, 3)")
    np.save(path, np.zeros((10, 3)))
    path.write_bytes(path.read_bytes() + bytes(24))
    refused(path, "longer than its header says")


@pytest.mark.parametrize("archived", [False, True])
def test_npy_header_length_is_checked_before_numpy_reads_it(tmp_path, archived):
    # Version 2.0 headers have a 4-byte length; numpy reads that many bytes in one call.
    data = b"\x93NUMPY\x02\x00" + struct.pack("<I", 2**31 - 1) + b"{'descr': '<f8'" + bytes(64)
    path = tmp_path / ("long.npz" if archived else "long.npy")
    if archived:
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("points.npy", data)
    else:
        path.write_bytes(data)
    refused(path, "2,147,483,647 bytes")


def test_npz_shift_must_be_finite(tmp_path):
    path = tmp_path / "shift.npz"
    np.savez(path, points=np.ones((3, 3)), shift=np.array([np.nan, 0.0, 0.0]))
    refused(path, "'shift' is not finite")


# --- text --------------------------------------------------------------------------------


def test_text_cut_mid_number_is_refused_naming_the_line(tmp_path):
    path = tmp_path / "cut.xyz"
    path.write_text("1.000 2.000 3.000\n4.000 5.000 6.000\n7.000 8.000 9.0")
    refused(path, "line 3", "'9.0'", "cut off")
    path.write_text("1.000,2.000,3.000\n4.000,5.000,6.000\n7.000,8.")
    refused(path, "line 3", "2 values", "cut off")


def test_text_whose_complete_last_line_has_no_newline_still_reads(tmp_path):
    path = tmp_path / "full.csv"
    path.write_text("x,y,z\n1.000,2.000,3.000\n4.000,5.000,6.000\n7.000,8.000,9.125")
    assert read_scan(path).global_points[-1].tolist() == [7.0, 8.0, 9.125]
    path.write_text("1 2 3.5\n4 5 6.25\n7 8 9")  # no fixed decimals to compare with
    assert len(read_scan(path)) == 3


# --- E57 ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_e57(tmp_path_factory) -> bytes:
    import pye57

    rng = np.random.default_rng(3)
    path = tmp_path_factory.mktemp("e57") / "small.e57"
    scan = {f"cartesian{a}": rng.uniform(-5, 5, 40) for a in "XYZ"}
    with pye57.E57(str(path), mode="w") as e57:
        e57.write_scan_raw(scan, name="station")
    return path.read_bytes()


@pytest.mark.parametrize(
    ("count", "fragment"),
    [("1000000000", "1,000,000,000 points"), ("-5", "negative point count (-5)")],
)
def test_e57_point_count_is_checked_against_the_file(small_e57, tmp_path, count, fragment):
    import re

    same = tmp_path / "same.e57"
    same.write_bytes(with_xml(small_e57, lambda xml: xml))
    assert len(read_scan(same)) == 40  # the rebuilt pages are valid
    path = tmp_path / "count.e57"
    path.write_bytes(
        with_xml(
            small_e57,
            lambda xml: re.sub(
                rb'recordCount="\d+"', b'recordCount="' + count.encode() + b'"', xml
            ),
        )  # fmt: skip
    )
    refused(path, fragment)


def test_e57_library_report_is_not_part_of_the_message(small_e57, tmp_path, capsys):
    path = tmp_path / "xml.e57"
    path.write_bytes(with_xml(small_e57, lambda xml: xml.replace(b"<name", b"<n@me", 1)))
    code, _, err = run(capsys, "info", path)
    assert_one_line_error(code, err, "xml.e57", "E57 file is damaged")
    assert "Debug info" not in err and "****" not in err


# --- numpy warnings ----------------------------------------------------------------------

_NAN_INF = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [np.nan, 1.0, 1.0], [np.inf, 2.0, 2.0],
            [1e300, 1.0, 1.0]]  # fmt: skip


def _ply_ascii(path: Path, rows, properties=("float x", "float y", "float z")) -> Path:
    header = ["ply", "format ascii 1.0", f"element vertex {len(rows)}"]
    header += [f"property {p}" for p in properties] + ["end_header"]
    path.write_text("\n".join(header) + "\n" + "".join(" ".join(map(str, r)) + "\n" for r in rows))
    return path


def _warning_files(folder: Path) -> list[Path]:
    header = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 5\nHEIGHT 1\n"
    pcd = folder / "nan.pcd"
    pcd.write_text(header + "POINTS 5\nDATA ascii\n" + "".join(f"{a} {b} {c}\n" for a, b, c in
                                                                _NAN_INF))  # fmt: skip
    xyz = folder / "nan.xyz"
    xyz.write_text("".join(f"{a} {b} {c} 1e300\n" for a, b, c in _NAN_INF))
    npy = folder / "nan.npy"
    np.save(npy, np.array(_NAN_INF))
    return [_ply_ascii(folder / "nan.ply", _NAN_INF), pcd, xyz, npy]


def test_nan_inf_and_overflow_give_no_numpy_warnings(tmp_path, capsys):
    for path in _warning_files(tmp_path):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cloud = read_scan(path)
        assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], path.name
        # float32 files overflow 1e300 to inf: those points go with the NaN/inf ones.
        assert len(cloud) in (2, 3) and np.isfinite(cloud.points).all()
        assert any("NaN or infinite coordinates" in note for note in cloud.notes)
        code, out, err = run(capsys, "info", path)
        assert code == 0 and err == "", err


def test_integer_properties_holding_nan_or_out_of_range_are_refused(tmp_path, capsys):
    path = _ply_ascii(tmp_path / "colour.ply", [[1, 2, 3, "nan"], [4, 5, 6, 7]],
                      ("float x", "float y", "float z", "uchar red"))  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        refused(path, "'red' is declared as uint8", "point 1 holds nan")
    code, _, err = run(capsys, "info", path)
    assert_one_line_error(code, err, "colour.ply", "'red'")
    path = _ply_ascii(tmp_path / "label.ply", [[1, 2, 3, 7], [4, 5, 6, 1e10]],
                      ("float x", "float y", "float z", "int label"))  # fmt: skip
    refused(path, "'label' is declared as int32", "point 2 holds 1e+10")
    pcd = tmp_path / "rgb.pcd"
    pcd.write_text("VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\n"
                   "WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3 -5\n4 5 6 7\n")  # fmt: skip
    refused(pcd, "'rgb' is declared as uint32", "point 1 holds -5")


def test_ascii_body_without_numbers_gives_no_numpy_warning(tmp_path):
    pcd = tmp_path / "empty_body.pcd"
    pcd.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                   "WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n\n")  # fmt: skip
    ply = _ply_ascii(tmp_path / "empty_body.ply", [])
    ply.write_text(ply.read_text().replace("vertex 0", "vertex 2") + "\n\n\n")
    for path in (pcd, ply):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            refused(path, "truncated")
        assert not caught, [str(w.message) for w in caught]
