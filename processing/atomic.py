"""Atomic file output: write to a temporary sibling, then rename over the target.

A crash or an error half-way leaves the previous file (if any) untouched, and
readers never see a half-written file. The temporary file sits in the target's
folder so the final ``os.replace`` is a rename within one file system.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from processing.errors import ScanWriteError


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _os_problem(error: OSError, folder: Path) -> str:
    """A user-facing sentence for a file-system refusal (read-only folder, full disk)."""
    reason = error.strerror or str(error)
    return f"the file system refused the write in {folder} ({reason})."


def _default_mode(target: Path) -> int:
    if target.exists():
        return target.stat().st_mode & 0o7777
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_output(path: str | Path, protect: tuple[Path | str | None, ...] = ()) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path``.

    ``protect`` lists files that must never be overwritten (the input scans):
    writing over one of them raises :class:`ScanWriteError` before anything
    is written.
    """
    target = Path(path)
    for guarded in protect:
        if guarded is not None and _same_file(target, Path(guarded)):
            raise ScanWriteError(
                target, "this is the file the layer was read from; choose another name."
            )
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise ScanWriteError(target, f"the folder {folder} does not exist.")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix, dir=folder)
    except OSError as error:
        raise ScanWriteError(target, _os_problem(error, folder)) from error
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        os.chmod(tmp, _default_mode(target))
        os.replace(tmp, target)
    except BaseException as error:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(error, OSError):
            raise ScanWriteError(target, _os_problem(error, folder)) from error
        raise
