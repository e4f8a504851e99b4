"""Editing E57 files below libE57: its 1024-byte pages each end in a CRC-32C of the other 1020.

A fuzzer that flips bits in an E57 file mostly trips the page checksums; to
reach the XML and the binary decoders with damaged content, tests edit the
logical bytes and rebuild the pages with valid checksums.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

PAGE = 1024
PAYLOAD = 1020


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
        table.append(crc)
    return table


_TABLE = _crc_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), the checksum of E57 pages."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def logical_bytes(physical: bytes) -> bytes:
    """The file's content without the page checksums."""
    return b"".join(physical[i : i + PAYLOAD] for i in range(0, len(physical), PAGE))


def paged(logical: bytes) -> bytes:
    """Logical bytes as pages with valid checksums (the last page padded with zeros)."""
    pages = []
    for start in range(0, len(logical), PAYLOAD):
        page = logical[start : start + PAYLOAD].ljust(PAYLOAD, b"\0")
        pages.append(page + crc32c(page).to_bytes(4, "big"))
    return b"".join(pages)


def xml_span(logical: bytes) -> tuple[int, int]:
    """(logical start, length) of the XML section, from the file header."""
    physical, length = struct.unpack_from("<QQ", logical, 24)
    return physical - 4 * (physical // PAGE), length


def with_xml(physical: bytes, edit: Callable[[bytes], bytes]) -> bytes:
    """The file with its XML section (which comes last) edited; header and pages rebuilt."""
    logical = logical_bytes(physical)
    start, length = xml_span(logical)
    xml = edit(logical[start : start + length])
    body = bytearray(logical[:start] + xml)
    struct.pack_into("<Q", body, 32, len(xml))
    struct.pack_into("<Q", body, 16, -(-len(body) // PAYLOAD) * PAGE)
    return paged(bytes(body))


def with_binary(physical: bytes, edit: Callable[[bytes], bytes]) -> bytes:
    """The file with the bytes between its header and its XML edited (same length)."""
    logical = logical_bytes(physical)
    start, _ = xml_span(logical)
    binary = edit(logical[48:start])
    assert len(binary) == start - 48
    return paged(logical[:48] + binary + logical[start:])
