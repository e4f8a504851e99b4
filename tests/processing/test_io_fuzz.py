"""Property-based fuzzing of every scan reader: damaged files give a cloud or ScanReadError.

Each format starts from a small valid file (written by ``write_scan``, pye57 or
by hand) and is damaged the way a fuzz campaign does it: truncation, bit
flips, header numbers overwritten with huge or negative values, NaN/inf in
the data, and the bytes saved under another format's extension. For every
damaged file ``read_scan`` must either return a usable cloud (finite points,
one value per point in every field) or raise ScanReadError, never another
exception, within 2 s and without allocating what a damaged header declares.

Memory is watched two ways: tracemalloc sees every Python and numpy
allocation (numpy reports its buffers to it), and the process's peak
resident size (``ru_maxrss``) must not grow by more than 512 MB during one
read, which also covers the C/Rust decoders (lazrs, libE57) tracemalloc
cannot see. The LAZ and E57 allocations that would abort the process are
checked in test_io_bombs.py in a subprocess.

``BUILDSCAN_FUZZ_EXAMPLES`` sets the examples per format (default 120, which
keeps this file near 30 s); a full campaign is e.g. ``BUILDSCAN_FUZZ_EXAMPLES=1500`` (a few minutes).
"""

from __future__ import annotations

import math
import os
import re
import resource
import struct
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from processing.cloud import PointCloud
from processing.errors import ScanReadError
from processing.io import read_scan, write_scan
from tests.processing import e57_pages

EXAMPLES = int(os.environ.get("BUILDSCAN_FUZZ_EXAMPLES", "120"))
READ_SECONDS = 2.0
PYTHON_MEMORY = 256 * 2**20
PROCESS_GROWTH_KB = 512 * 1024

FUZZ_SETTINGS = settings(
    derandomize=True,
    deadline=None,
    max_examples=EXAMPLES,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

#: Values a fuzzer writes into binary header fields, per field width.
HUGE_INTEGERS = {
    1: [0x00, 0x7F, 0x80, 0xFF],
    2: [0, 0x7FFF, 0x8000, 0xFFFF],
    4: [0, 2**31 - 1, 2**31, 2**32 - 1],
    8: [0, 2**63 - 1, 2**63, 2**64 - 1],
}
#: What replaces a number in a text header or text data.
TEXT_NUMBERS = ["-1", "-5", "0", "4294967296", "99999999999999999999", "1e308", "nan", "inf",
                "-inf", "1e-320", "0x10", ""]  # fmt: skip
FLOAT_SPECIALS = [float("nan"), float("inf"), float("-inf"), 1e308, -1e308, 3.4e38, 1e-310]


def _lzf_literals(data: bytes) -> bytes:
    """An LZF stream of literal runs only (valid, if no smaller than the input)."""
    out = bytearray()
    for start in range(0, len(data), 32):
        run = data[start : start + 32]
        out += bytes([len(run) - 1]) + run
    return bytes(out)


def _base_cloud() -> PointCloud:
    rng = np.random.default_rng(8)
    n = 60
    return PointCloud.from_global(
        rng.uniform(0, 10, (n, 3)) + [500_000.0, 5_000_000.0, 20.0],
        {
            "intensity": rng.uniform(0, 1000, n).astype(np.float32),
            "rgb": rng.integers(0, 256, (n, 3)).astype(np.uint8),
            "classification": rng.integers(0, 7, n).astype(np.uint8),
        },
    )


def _pcd(kind: str, body: bytes, n: int) -> bytes:
    return (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
        f"COUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
        f"DATA {kind}\n"
    ).encode() + body


def _write_bases(folder: Path) -> dict[str, tuple[str, bytes]]:
    """Format name -> (extension, bytes of a small valid file)."""
    cloud = _base_cloud()
    bases: dict[str, tuple[str, bytes]] = {}
    for name, ext in [("ply_binary", ".ply"), ("las", ".las"), ("laz", ".laz"),
                      ("xyz", ".xyz"), ("csv", ".csv"), ("npz", ".npz")]:  # fmt: skip
        bases[name] = (ext, write_scan(cloud, folder / f"base{ext}").read_bytes())
    xyz = np.random.default_rng(9).uniform(-5, 5, (40, 3))
    intensity = np.arange(40, dtype=np.float32)
    rows = "".join(f"{a:.4f} {b:.4f} {c:.4f} {i:.1f}\n" for (a, b, c), i in zip(xyz, intensity,
                                                                                 strict=True))  # fmt: skip
    bases["ply_ascii"] = (
        ".ply",
        b"ply\nformat ascii 1.0\nelement vertex 40\nproperty float x\nproperty float y\n"
        b"property float z\nproperty float intensity\nelement face 0\n"
        b"property list uchar int vertex_indices\nend_header\n" + rows.encode(),
    )
    bases["pcd_ascii"] = (".pcd", _pcd("ascii", rows.encode(), 40))
    table = np.column_stack([xyz.astype("<f4"), intensity.astype("<f4")])
    bases["pcd_binary"] = (".pcd", _pcd("binary", table.tobytes(), 40))
    columns = table.T.copy().tobytes()  # structure of arrays
    packed = _lzf_literals(columns)
    bases["pcd_compressed"] = (
        ".pcd",
        _pcd("binary_compressed", struct.pack("<II", len(packed), len(columns)) + packed, 40),
    )
    npy = folder / "base.npy"
    np.save(npy, np.column_stack([xyz, intensity]))
    bases["npy"] = (".npy", npy.read_bytes())
    bases["e57"] = (".e57", _e57(folder / "base.e57", xyz))
    return bases


def _e57(path: Path, xyz: np.ndarray) -> bytes:
    import pye57

    scan = {f"cartesian{a}": xyz[:, i] for i, a in enumerate("XYZ")}
    scan["intensity"] = np.linspace(0, 1, len(xyz))
    with pye57.E57(str(path), mode="w") as e57:
        e57.write_scan_raw(scan, name="station", translation=np.array([10.0, 20.0, 0.0]))
    return path.read_bytes()


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    return _write_bases(tmp_path_factory.mktemp("fuzz_bases"))


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def _header_end(name: str, data: bytes) -> int:
    """Where the header (the part worth overwriting with huge numbers) ends."""
    if name.startswith(("ply", "pcd")):
        marker = b"end_header\n" if name.startswith("ply") else b"DATA "
        found = data.find(marker)
        return len(data) if found < 0 else found + len(marker)
    if name in ("las", "laz") and len(data) >= 100:
        # Header, VLRs and the LAZ chunk-table offset.
        return min(struct.unpack_from("<I", data, 96)[0] + 8, len(data))
    return min({"npy": 128, "e57": 48}.get(name, len(data)), len(data))


# --- mutations ---------------------------------------------------------------------------


def _truncate(data: bytes, draw) -> bytes:
    return data[: draw(st.integers(1, len(data) - 1))]


def _flip_bits(data: bytes, draw) -> bytes:
    out = bytearray(data)
    for position in draw(st.lists(st.integers(0, len(data) * 8 - 1), min_size=1, max_size=8)):
        out[position // 8] ^= 1 << (position % 8)
    return bytes(out)


def _huge_header_integer(name: str, data: bytes, draw) -> bytes:
    end = _header_end(name, data)
    numbers = list(re.finditer(rb"-?\d+", data[:end]))
    if name.startswith(("ply", "pcd")) and numbers:
        match = numbers[draw(st.integers(0, len(numbers) - 1))]
        value = draw(st.sampled_from(TEXT_NUMBERS)).encode()
        return data[: match.start()] + value + data[match.end() :]
    width = draw(st.sampled_from([1, 2, 4, 8]))
    offset = draw(st.integers(0, max(end - width, 0)))
    value = draw(st.sampled_from(HUGE_INTEGERS[width]))
    out = bytearray(data)
    out[offset : offset + width] = value.to_bytes(width, "little")
    return bytes(out[: len(data)])


def _non_finite_data(name: str, data: bytes, draw) -> bytes:
    special = draw(st.sampled_from(FLOAT_SPECIALS))
    if name in ("xyz", "csv", "ply_ascii", "pcd_ascii"):
        start = _header_end(name, data) if name.startswith(("ply", "pcd")) else 0
        numbers = list(re.finditer(rb"-?\d+\.\d+", data[start:]))
        if not numbers:
            return data
        match = numbers[draw(st.integers(0, len(numbers) - 1))]
        text = draw(st.sampled_from(["nan", "inf", "-inf", "1e309", "-1e400", "1e38"])).encode()
        return data[: start + match.start()] + text + data[start + match.end() :]
    width = draw(st.sampled_from([4, 8]))
    if len(data) < width:
        return data
    start = min(_header_end(name, data), len(data) - width)
    offset = draw(st.integers(start, len(data) - width))
    out = bytearray(data)
    with np.errstate(over="ignore"):  # 1e308 as float32 is inf: that is the point
        packed = np.array(special, dtype="<f4" if width == 4 else "<f8").tobytes()
    out[offset : offset + width] = packed
    return bytes(out)


def _e57_content(data: bytes, draw) -> bytes:
    """An E57 file damaged behind valid page checksums: its XML or its binary section."""
    logical = e57_pages.logical_bytes(data)
    try:
        start, length = e57_pages.xml_span(logical)
    except struct.error:
        return data
    if length <= 0 or start <= 48 or start + length > len(logical):
        return data  # the header itself is damaged: nothing to reach behind it
    if draw(st.booleans()):

        def edit_xml(xml: bytes) -> bytes:
            numbers = list(re.finditer(rb"-?\d+(\.\d+)?(e[-+]?\d+)?", xml))
            if numbers and draw(st.booleans()):
                match = numbers[draw(st.integers(0, len(numbers) - 1))]
                value = draw(st.sampled_from(TEXT_NUMBERS)).encode()
                return xml[: match.start()] + value + xml[match.end() :]
            return _flip_bits(xml, draw) if xml else xml

        return e57_pages.with_xml(data, edit_xml)
    return e57_pages.with_binary(
        data, lambda binary: _flip_bits(binary, draw) if binary else binary
    )


MUTATIONS = ("truncate", "flip", "header", "non_finite")


@st.composite
def damaged(draw, name: str, data: bytes) -> bytes:
    """One to three mutations of the base file."""
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(MUTATIONS + (("e57",) if name == "e57" else ())))
        if len(data) < 2:
            break
        if kind == "truncate":
            data = _truncate(data, draw)
        elif kind == "flip":
            data = _flip_bits(data, draw)
        elif kind == "header":
            data = _huge_header_integer(name, data, draw)
        elif kind == "e57":
            data = _e57_content(data, draw)
        else:
            data = _non_finite_data(name, data, draw)
    return data


# --- the property ------------------------------------------------------------------------


def check_read(path: Path) -> PointCloud | ScanReadError:
    """read_scan gives a valid cloud or ScanReadError, fast and without a memory bomb."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    start = time.perf_counter()
    try:
        result: PointCloud | ScanReadError = read_scan(path)
    except ScanReadError as error:
        result = error
    finally:
        elapsed = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert elapsed < READ_SECONDS, f"{elapsed:.1f} s"
    assert peak < PYTHON_MEMORY, f"{peak / 2**20:.0f} MB allocated"
    assert growth < PROCESS_GROWTH_KB, f"resident size grew by {growth / 1024:.0f} MB"
    if isinstance(result, ScanReadError):
        message = str(result)
        assert path.name in message and "\n" not in message.strip(), message
        return result
    n = len(result.points)
    assert n > 0 and result.points.shape == (n, 3)
    assert np.isfinite(result.points).all() and np.isfinite(result.shift).all()
    for key, values in result.fields.items():
        assert len(values) == n, key
    return result


FORMATS = ["ply_ascii", "ply_binary", "pcd_ascii", "pcd_binary", "pcd_compressed", "las", "laz",
           "e57", "xyz", "csv", "npy", "npz"]  # fmt: skip


def test_every_base_file_reads(bases, scratch):
    for name in FORMATS:
        ext, data = bases[name]
        path = scratch / f"{name}{ext}"
        path.write_bytes(data)
        assert isinstance(check_read(path), PointCloud), name


@pytest.mark.parametrize("name", FORMATS)
def test_damaged_files_give_a_cloud_or_a_scan_read_error(bases, scratch, name):
    ext, base = bases[name]
    path = scratch / f"damaged_{name}{ext}"

    @FUZZ_SETTINGS
    @given(data=damaged(name, base))
    def read_damaged(data):
        path.write_bytes(data)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_read(path)
        # A warning would be printed on stderr besides the one-line message.
        assert not caught, [str(w.message) for w in caught]

    read_damaged()


WRONG_EXTENSIONS = [".ply", ".pcd", ".las", ".laz", ".e57", ".xyz", ".csv", ".txt", ".npy",
                    ".npz", ".pts"]  # fmt: skip


FAMILY = {".laz": ".las", ".csv": ".xyz", ".txt": ".xyz", ".pts": ".xyz"}


@FUZZ_SETTINGS
@given(
    name=st.sampled_from(FORMATS),
    ext=st.sampled_from(WRONG_EXTENSIONS),
    cut=st.floats(0.0, 1.0),
)
def test_files_under_another_extension(bases, scratch, name, ext, cut):
    real_ext, data = bases[name]
    if cut < 0.5:  # half of the cases also truncated
        data = data[: max(1, math.floor(len(data) * (0.5 + cut)))]
    path = scratch / f"renamed_{name}{ext}"
    path.write_bytes(data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = check_read(path)
    assert not caught, [str(w.message) for w in caught]
    if isinstance(result, PointCloud) and FAMILY.get(ext, ext) != FAMILY.get(real_ext, real_ext):
        # Read by its content: the user is told the extension is wrong.
        assert any("extension" in note for note in result.notes)
