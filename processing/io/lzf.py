"""LZF decompression (the codec of PCD ``binary_compressed``), in pure Python.

The format (liblzf's ``lzf_d.c``) is a stream of tokens: a control byte below
32 starts a literal run of ``ctrl + 1`` bytes; otherwise its top three bits are
a back-reference length (7 means "add the next byte") and its low five bits
plus the next byte an offset back into the output. The loop works on whole
runs with slice assignment, so it costs one Python iteration per token, not
per byte: the 307,200-point PCL table scene decodes in well under a second.
No maintained LZF decoder installs from a wheel everywhere (python-lzf is a
source-only C extension), hence this one.
"""

from __future__ import annotations


class LzfError(ValueError):
    """The compressed stream is corrupt or does not match the expected size."""


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF stream that must expand to exactly ``expected_size`` bytes.

    Parameters
    ----------
    data
        The compressed bytes.
    expected_size
        The decompressed size declared by the container.

    Returns
    -------
    bytes
        The decompressed data.

    Raises
    ------
    LzfError
        When a token runs past either buffer or the output size is wrong.

    Examples
    --------
    >>> lzf_decompress(bytes([2]) + b"abc" + bytes([0x20, 0x02]), 6)
    b'abcabc'
    """
    src = memoryview(bytes(data))
    out = bytearray(expected_size)
    in_len = len(src)
    ip = 0
    op = 0
    while ip < in_len:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > in_len or op + length > expected_size:
                raise LzfError("literal run past the end of the data")
            out[op : op + length] = src[ip : ip + length]
            ip += length
            op += length
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= in_len:
                raise LzfError("truncated back-reference")
            length += src[ip]
            ip += 1
        if ip >= in_len:
            raise LzfError("truncated back-reference")
        ref = op - ((ctrl & 0x1F) << 8) - src[ip] - 1
        ip += 1
        length += 2
        if ref < 0 or op + length > expected_size:
            raise LzfError("back-reference outside the decoded data")
        distance = op - ref
        if distance >= length:
            out[op : op + length] = out[ref : ref + length]
        else:
            # Overlapping copy repeats the last `distance` bytes (run-length style).
            pattern = bytes(out[ref:op])
            repeats = -(-length // distance)
            out[op : op + length] = (pattern * repeats)[:length]
        op += length
    if op != expected_size:
        raise LzfError(f"decoded {op} bytes, expected {expected_size}")
    return bytes(out)
