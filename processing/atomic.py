"""Atomic file output: write to a temporary sibling, then rename over the target.

A crash or an error half-way leaves the previous file (if any) untouched, and
readers never see a half-written file. The temporary file sits in the target's
folder so the final ``os.replace`` is a rename within one file system.

Every output also refuses to replace a file the running command (or, in the
window, the session) has read: readers call :func:`register_input`, and
:func:`atomic_output` checks the target against those files before anything is
written, through symbolic and hard links (the same device and inode). The CLI
opens an :func:`input_scope` around each command so that its inputs are its
own; without a scope the inputs belong to the process (the window's session).

Temporary files are named ``.NAME.buildscan-PID-RANDOM.tmp.SUFFIX`` after the
process writing them, so a later write to the same target can remove the ones
a killed process left behind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import tempfile
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path

from processing.errors import ScanWriteError

__all__ = [
    "atomic_output",
    "check_output_path",
    "input_scope",
    "overwritten_input",
    "register_input",
    "registered_inputs",
    "stale_temporary_files",
    "temporary_prefix",
]

#: Marks BuildScan's temporary files (with the owning process id after it).
TEMP_TAG = "buildscan"


# --- inputs ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Input:
    """A file that was read: the path as given (for messages) and as an absolute path."""

    path: Path
    absolute: Path
    device: int
    inode: int


_lock = threading.Lock()
# The process's inputs, used while no scope is open (the window's session).
_session: list[_Input] = []
# Open scopes, innermost last; a module-level stack (not a context variable) so that
# worker threads started inside a scope register into it.
_scopes: list[list[_Input]] = []


def _registry() -> list[_Input]:
    return _scopes[-1] if _scopes else _session


def register_input(path: str | Path | None) -> None:
    """Record that ``path`` is read: no atomic output may replace it in this scope.

    A missing file (or ``None``) is ignored: there is nothing to protect.
    """
    if path is None:
        return
    given = Path(path)
    absolute = Path(os.path.abspath(given))
    try:
        status = os.stat(absolute)
    except (OSError, ValueError):
        return
    entry = _Input(given, absolute, status.st_dev, status.st_ino)
    with _lock:
        registry = _registry()
        if entry not in registry:
            registry.append(entry)


def registered_inputs() -> tuple[Path, ...]:
    """The files registered in the current scope, as given, in order of registration."""
    with _lock:
        return tuple(entry.path for entry in _registry())


@contextlib.contextmanager
def input_scope() -> Iterator[None]:
    """A fresh set of inputs for the duration of the block (one CLI command, one test)."""
    scope: list[_Input] = []
    with _lock:
        _scopes.append(scope)
    try:
        yield
    finally:
        with _lock:
            # Removed by identity: scopes of other threads may have been opened since.
            for index in range(len(_scopes) - 1, -1, -1):
                if _scopes[index] is scope:
                    del _scopes[index]
                    break


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        status = os.stat(path)
    except (OSError, ValueError):
        return None
    return status.st_dev, status.st_ino


def overwritten_input(target: str | Path) -> Path | None:
    """The registered input that writing ``target`` would replace, or None.

    Only an existing target can destroy anything. It matches an input that is
    the same file (same device and inode, so a symbolic or hard link to the
    input matches too) while the input's path still names the file that was
    read: an input deleted or replaced since then protects nothing.
    """
    wanted = _identity(Path(target))
    if wanted is None:
        return None
    with _lock:
        entries = tuple(_registry())
    for entry in entries:
        if (entry.device, entry.inode) == wanted and _identity(entry.absolute) == wanted:
            return entry.path
    return None


def check_output_path(target: str | Path, protect: Iterable[Path | str | None] = ()) -> None:
    """Raise :class:`ScanWriteError` when writing ``target`` would replace an input.

    ``protect`` lists further files never to overwrite (the file a layer was
    read from), checked in the same way as the registered inputs.
    """
    target = Path(target)
    wanted = _identity(target)
    if wanted is None:
        return
    for guarded in protect:
        if guarded is not None and _identity(Path(guarded)) == wanted:
            raise ScanWriteError(
                target,
                f"this is the file the layer was read from ({guarded}); choose another name.",
            )
    source = overwritten_input(target)
    if source is not None:
        raise ScanWriteError(target, f"this is the input file {source}; choose another name.")


# --- temporary files ---------------------------------------------------------------------
def temporary_prefix(target: Path, pid: int | None = None) -> str:
    """The name prefix of temporary files for ``target`` written by process ``pid``."""
    return f".{target.name}.{TEMP_TAG}-{os.getpid() if pid is None else pid}-"


def _temporary_suffix(target: Path) -> str:
    # The real suffix stays last: some writers pick the format from it (numpy adds .npz).
    return f".tmp{target.suffix}"


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` may still run (true when this cannot be told)."""
    if pid <= 0 or os.name != "posix":
        return True  # cannot tell: keep the file
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists but belongs to someone else (EPERM), or unknown
    return True


def stale_temporary_files(target: str | Path) -> list[Path]:
    """Temporary files for ``target`` whose writing process no longer runs."""
    target = Path(target)
    folder = target.parent if str(target.parent) else Path(".")
    start = f".{target.name}.{TEMP_TAG}-"
    end = _temporary_suffix(target)
    stale = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return []
    for entry in entries:
        name = entry.name
        if not (name.startswith(start) and name.endswith(end)):
            continue
        pid_text = name[len(start) :].split("-", 1)[0]
        if not pid_text.isdigit():
            continue
        try:
            is_file = entry.is_file(follow_symlinks=False)
        except OSError:
            continue
        if is_file and not process_alive(int(pid_text)):
            stale.append(folder / name)
    return stale


def _remove_stale_temporary_files(target: Path) -> None:
    for path in stale_temporary_files(target):
        with contextlib.suppress(OSError):
            path.unlink()


# --- output ------------------------------------------------------------------------------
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
def atomic_output(path: str | Path, protect: Iterable[Path | str | None] = ()) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path``.

    Writing over a registered input (:func:`register_input`) or over one of
    the files in ``protect`` raises :class:`ScanWriteError` before anything
    is written. Temporary files that killed processes left for the same
    target are removed first.
    """
    target = Path(path)
    check_output_path(target, tuple(protect))
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise ScanWriteError(target, f"the folder {folder} does not exist.")
    _remove_stale_temporary_files(target)
    tmp: Path | None = None
    try:
        try:
            fd, tmp_name = tempfile.mkstemp(
                prefix=temporary_prefix(target), suffix=_temporary_suffix(target), dir=folder
            )
        except OSError as error:
            raise ScanWriteError(target, _os_problem(error, folder)) from error
        tmp = Path(tmp_name)
        os.close(fd)
        yield tmp
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        os.chmod(tmp, _default_mode(target))
        os.replace(tmp, target)
        tmp = None
    except BaseException as error:
        if tmp is not None:
            with contextlib.suppress(OSError):
                tmp.unlink()
        if isinstance(error, OSError):
            raise ScanWriteError(target, _os_problem(error, folder)) from error
        raise
