"""Byte-level mutators of the fuzz campaign: each takes bytes (and a seeded RNG) and
returns damaged bytes, so a case is reproducible from its seed alone.

The format-aware ones know just enough of each layout to hit the fields a reader
trusts: the LAS public header block, the text headers of PLY and PCD, the size
words of a PCD ``binary_compressed`` body, the dictionary header of an NPY array.
"""

from __future__ import annotations

import ast
import io
import random
import re
import struct
import zipfile

# --- generic -----------------------------------------------------------------------------------


def truncate(data: bytes, rng: random.Random, *, header_bytes: int = 0) -> tuple[bytes, str]:
    """A prefix of ``data``: empty, inside the header, mid-body, or one byte short."""
    if not data:
        return data, "empty already"
    choice = rng.randrange(4)
    if choice == 0:
        cut = 0
    elif choice == 1 and header_bytes > 1:
        cut = rng.randrange(1, min(header_bytes, len(data)))
    elif choice == 2:
        cut = rng.randrange(1, len(data))
    else:
        cut = len(data) - 1
    return data[:cut], f"truncated to {cut} of {len(data)} bytes"


def truncate_mid_number(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """Cut a text file inside a number (between two digits), so the last value is partial."""
    spots = [m.start() + 1 for m in re.finditer(rb"\d\d", data[len(data) // 2 :])]
    if not spots:
        return truncate(data, rng)
    cut = len(data) // 2 + rng.choice(spots)
    return data[:cut], f"cut mid-number at byte {cut} of {len(data)}"


def flip_bits(
    data: bytes, rng: random.Random, count: int, *, within: int | None = None
) -> tuple[bytes, str]:
    """``count`` distinct bits flipped, all in the first ``within`` bytes when given."""
    if not data:
        return data, "no bits to flip"
    span = len(data) if within is None else max(1, min(within, len(data)))
    buffer = bytearray(data)
    bits = rng.sample(range(span * 8), min(count, span * 8))
    for bit in bits:
        buffer[bit // 8] ^= 1 << (bit % 8)
    where = f"the first {span} bytes" if within is not None else "the file"
    return bytes(buffer), f"{len(bits)} bit(s) flipped in {where}"


def overwrite(data: bytes, offset: int, value: bytes) -> bytes:
    """``data`` with ``value`` written at ``offset`` (the file grows if needed)."""
    buffer = bytearray(data)
    if len(buffer) < offset + len(value):
        buffer.extend(b"\0" * (offset + len(value) - len(buffer)))
    buffer[offset : offset + len(value)] = value
    return bytes(buffer)


# --- LAS / LAZ public header ------------------------------------------------------------------
#: name -> (offset, struct format) in the LAS 1.x public header block.
LAS_FIELDS = {
    "header_size": (94, "<H"),
    "point_data_offset": (96, "<I"),
    "vlr_count": (100, "<I"),
    "point_format": (104, "<B"),
    "record_length": (105, "<H"),
    "legacy_point_count": (107, "<I"),
    "x_scale": (131, "<d"),
    "y_scale": (139, "<d"),
    "z_scale": (147, "<d"),
    "x_offset": (155, "<d"),
    "max_x": (179, "<d"),
    "min_x": (187, "<d"),
    "evlr_offset": (235, "<Q"),
    "evlr_count": (243, "<I"),
    "point_count": (247, "<Q"),
}


def las_field(data: bytes, name: str) -> int | float:
    offset, fmt = LAS_FIELDS[name]
    return struct.unpack_from(fmt, data, offset)[0]


def las_set(data: bytes, name: str, value: int | float) -> bytes:
    """The LAS header field ``name`` set to ``value`` (clamped to the field's range)."""
    offset, fmt = LAS_FIELDS[name]
    if fmt[1] in "BHIQ":
        value = max(0, min(int(value), 2 ** (8 * struct.calcsize(fmt)) - 1))
    return overwrite(data, offset, struct.pack(fmt, value))


def las_one_byte(data: bytes, offset: int, value: int) -> bytes:
    """One byte of the header changed (the campaign's 'offset 100' VLR-count bomb)."""
    return overwrite(data, offset, bytes([value & 0xFF]))


# --- PLY / PCD text headers -----------------------------------------------------------------


def _header_end(data: bytes, marker: bytes) -> int:
    position = data.find(marker)
    if position < 0:
        return -1
    newline = data.find(b"\n", position + 1)
    return len(data) if newline < 0 else newline + 1


def ply_header_end(data: bytes) -> int:
    return _header_end(data, b"end_header")


def pcd_header_end(data: bytes) -> int:
    return _header_end(data, b"\nDATA ")


def ply_set_count(data: bytes, element: str, count: int | str) -> bytes:
    """``element ELEMENT N`` of the PLY header rewritten to ``count``."""
    end = ply_header_end(data)
    head, body = data[:end], data[end:]
    pattern = re.compile(rb"^(element " + element.encode() + rb" )\S+", re.M)
    return pattern.sub(lambda m: m.group(1) + str(count).encode(), head, count=1) + body


def ply_set_format(data: bytes, fmt: str) -> bytes:
    end = ply_header_end(data)
    head, body = data[:end], data[end:]
    return re.sub(rb"^format \S+", b"format " + fmt.encode(), head, count=1, flags=re.M) + body


def pcd_set(data: bytes, key: str, value: str) -> bytes:
    """The PCD header line ``KEY ...`` replaced by ``KEY value``."""
    end = pcd_header_end(data)
    head, body = data[:end], data[end:]
    pattern = re.compile(rb"^" + key.encode() + rb" [^\n]*", re.M)
    return pattern.sub(lambda _m: f"{key} {value}".encode(), head, count=1) + body


def pcd_compressed_sizes(data: bytes, compressed: int | None, uncompressed: int | None) -> bytes:
    """The two uint32 size words that open a ``binary_compressed`` body, overwritten."""
    end = pcd_header_end(data)
    if compressed is not None:
        data = overwrite(data, end, struct.pack("<I", compressed & 0xFFFFFFFF))
    if uncompressed is not None:
        data = overwrite(data, end + 4, struct.pack("<I", uncompressed & 0xFFFFFFFF))
    return data


def ply_binary_nonfinite(data: bytes, rng: random.Random, value: float) -> tuple[bytes, str]:
    """A vertex coordinate of a binary little-endian PLY (leading double x, y, z) set to
    ``value``; the record size comes from the header's scalar properties."""
    end = ply_header_end(data)
    header = data[:end].decode("ascii", errors="replace")
    sizes = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
             "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
             "float": 4, "float32": 4, "double": 8, "float64": 8}  # fmt: skip
    record, count, in_vertex = 0, 0, False
    for line in header.splitlines():
        words = line.split()
        if words[:2] == ["element", "vertex"]:
            in_vertex, count = True, int(words[2])
        elif words[:1] == ["element"]:
            in_vertex = False
        elif in_vertex and words[:1] == ["property"] and len(words) == 3:
            record += sizes.get(words[1], 4)
    if count < 1 or record < 24:
        return data, "no binary vertex to poison"
    index, axis = rng.randrange(count), rng.randrange(3)
    offset = end + index * record + axis * 8
    return overwrite(data, offset, struct.pack("<d", value)), (
        f"vertex {index} coordinate {'xyz'[axis]} set to {value!r}"
    )


# --- text bodies ------------------------------------------------------------------------------
_NUMBER = re.compile(rb"-?\d+\.\d+(?:e[-+]?\d+)?")


def text_nonfinite(
    data: bytes, rng: random.Random, token: bytes, *, skip: int = 0
) -> tuple[bytes, str]:
    """One number after byte ``skip`` replaced by ``token`` (nan, inf, 1e400, ...)."""
    matches = list(_NUMBER.finditer(data, skip))
    if not matches:
        return data, "no number to poison"
    match = rng.choice(matches)
    return data[: match.start()] + token + data[match.end() :], (
        f"number at byte {match.start()} replaced by {token.decode()}"
    )


# --- NPY / NPZ --------------------------------------------------------------------------------


def npy_header(data: bytes) -> tuple[dict, int, int]:
    """(header dict, header start, data start) of an NPY 1.0/2.0 file."""
    if data[:6] != b"\x93NUMPY":
        raise ValueError("not an NPY file")
    major = data[6]
    if major == 1:
        (length,) = struct.unpack_from("<H", data, 8)
        start = 10
    else:
        (length,) = struct.unpack_from("<I", data, 8)
        start = 12
    header = ast.literal_eval(data[start : start + length].decode("latin1"))
    return header, start, start + length


def npy_rewrite(data: bytes, **changes) -> bytes:
    """The NPY file with header keys (``shape``, ``descr``, ``fortran_order``) replaced;
    written as NPY 2.0 so any header length fits, the data bytes kept as they were."""
    header, _start, body = npy_header(data)
    header.update(changes)
    text = repr(header).encode("latin1")
    pad = (-(12 + len(text) + 1)) % 64
    text = text + b" " * pad + b"\n"
    return b"\x93NUMPY\x02\x00" + struct.pack("<I", len(text)) + text + data[body:]


def npz_members(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def npz_pack(members: dict[str, bytes], *, compress: bool = False) -> bytes:
    buffer = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buffer, "w", method) as archive:
        for name, payload in members.items():
            archive.writestr(name, payload)
    return buffer.getvalue()


# --- LZF (PCD binary_compressed) ----------------------------------------------------------------


def lzf_literal(raw: bytes) -> bytes:
    """A valid LZF stream of ``raw`` made of literal runs only (control byte = run - 1)."""
    out = bytearray()
    for start in range(0, len(raw), 32):
        run = raw[start : start + 32]
        out.append(len(run) - 1)
        out.extend(run)
    return bytes(out)
