"""Project folders: every layer of a session plus the application state, saved losslessly.

A project is a folder::

    my_survey/
        project.json      format, version, the layers in order, the app state
        layer_000.npz     one NumPy archive per layer
        layer_001.npz

``project.json`` holds ``{"format": "buildscan-project", "version": 1,
"layers": [{"file", "name", "source", "points", "fields"}, ...], "state": {...}}``.
``state`` is whatever JSON-ready dictionary the application hands over (layer
visibility, colouring, point size, parameters, class colours, history); this
module stores it verbatim and gives it back.

Each layer archive is BuildScan's lossless NPZ scan layout
(:mod:`processing.io.numpy_io`): ``points`` (local float64), ``shift``,
``name``, ``class_names`` (JSON text) and one array per field. Nothing is
pickled, so opening a project can never run code from it, and a layer file
opens on its own as a scan.

Saving is atomic: everything is written into a hidden sibling folder, which is
then swapped in for the old one; a failure at any point leaves the previous
project as it was.

Examples
--------
>>> import tempfile, numpy as np
>>> from pathlib import Path
>>> from processing.cloud import PointCloud
>>> folder = Path(tempfile.mkdtemp()) / "survey"
>>> layer = PointCloud(np.zeros((2, 3)), name="scan")
>>> _ = save_project(folder, Project(layers=(layer,), state={"point_size": 3}))
>>> load_project(folder).state
{'point_size': 3}
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from processing.cloud import PointCloud
from processing.errors import BuildScanError, ProjectError, ScanReadError
from processing.progress import ProgressCallback, report

PROJECT_FORMAT = "buildscan-project"
PROJECT_VERSION = 1
PROJECT_FILE = "project.json"


@dataclass(frozen=True)
class Project:
    """The layers of a session, in display order, and the JSON-ready application state."""

    layers: tuple[PointCloud, ...] = ()
    state: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "layers", tuple(self.layers))


# --- one layer <-> one NPZ archive ---------------------------------------------------------
# The archive is exactly what ``write_scan(cloud, "x.npz")`` writes, so a layer file
# can also be opened on its own as a scan.
def _write_layer(cloud: PointCloud, path: Path) -> None:
    from processing.io.numpy_io import write_npz

    try:
        write_npz(cloud, path)
    except TypeError as error:
        raise ProjectError(f"Cannot save layer '{cloud.name}': {error}.") from error


def _read_layer(path: Path, source: str | None) -> PointCloud:
    from processing.io.numpy_io import read_npz

    try:
        raw = read_npz(path)
    except ScanReadError as error:
        raise ProjectError(f"Layer file {path} is damaged: {error.problem}") from error
    except FileNotFoundError as error:
        raise ProjectError(f"Layer file {path} is missing from the project.") from error
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as error:
        # np.load's complaints about truncated archives and pickled arrays.
        raise ProjectError(f"Layer file {path} is corrupt: {error}") from error
    if raw.local_points is None or raw.shift is None:
        raise ProjectError(f"Layer file {path} is damaged: it has no global shift.")
    try:
        return PointCloud(
            points=raw.local_points,
            shift=raw.shift,
            fields=raw.fields,
            class_names=raw.class_names,
            name=raw.name if raw.name is not None else path.stem,
            source=Path(source) if source else None,
        )
    except (BuildScanError, ValueError) as error:
        raise ProjectError(f"Layer file {path} is inconsistent: {error}") from error


# --- saving ------------------------------------------------------------------------------------
def _check_target(folder: Path) -> None:
    if folder.exists() and not folder.is_dir():
        raise ProjectError(f"Cannot save the project to {folder}: it is a file, not a folder.")
    if folder.is_dir() and not (folder / PROJECT_FILE).is_file() and any(folder.iterdir()):
        # Swapping a folder out deletes it: never do that to a folder that is not ours.
        raise ProjectError(
            f"Cannot save the project to {folder}: the folder is not empty and is not a "
            "BuildScan project. Choose a new or empty folder."
        )
    if not folder.parent.is_dir():
        raise ProjectError(
            f"Cannot save the project to {folder}: the folder {folder.parent} does not exist."
        )


def _old_layer_files(folder: Path) -> set[str]:
    """Layer files listed by the project being replaced (they are not carried over)."""
    try:
        document = json.loads((folder / PROJECT_FILE).read_text(encoding="utf-8"))
        return {str(layer["file"]) for layer in document.get("layers", [])}
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return set()


def save_project(
    folder: str | Path,
    project: Project,
    *,
    progress: ProgressCallback | None = None,
) -> Path:
    """Save ``project`` into ``folder`` atomically, replacing any project there.

    Parameters
    ----------
    folder
        The project folder; created if missing. An existing folder must be a
        BuildScan project or empty. Files the user put there that are not part
        of the old project are kept.
    project
        Layers (saved losslessly: local float64 points, shift, every field,
        class names) and the JSON-ready state.
    progress
        Optional progress callback (one step per layer).

    Returns
    -------
    Path
        The project folder.

    Raises
    ------
    ProjectError
        If the state is not JSON-serialisable, the folder is unusable or any
        file cannot be written; the previous project is then untouched.
    """
    folder = Path(folder).absolute()
    _check_target(folder)
    try:
        state_text = json.dumps(project.state)
    except (TypeError, ValueError) as error:
        raise ProjectError(
            f"Cannot save the project: its state is not JSON data ({error})."
        ) from error
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.saving-", dir=folder.parent))
    except OSError as error:
        raise ProjectError(
            f"Cannot save the project to {folder}: {error.strerror or error}"
        ) from error
    try:
        layers = []
        n_layers = len(project.layers)
        for index, cloud in enumerate(project.layers):
            report(progress, index / (n_layers + 1), f"Saving layer '{cloud.name}'")
            file_name = f"layer_{index:03d}.npz"
            _write_layer(cloud, staging / file_name)
            layers.append(
                {
                    "file": file_name,
                    "name": cloud.name,
                    "source": str(cloud.source) if cloud.source is not None else None,
                    "points": len(cloud),
                    "fields": sorted(cloud.fields),
                }
            )
        document = {
            "format": PROJECT_FORMAT,
            "version": PROJECT_VERSION,
            "layers": layers,
            "state": json.loads(state_text),
        }
        (staging / PROJECT_FILE).write_text(json.dumps(document, indent=2), encoding="utf-8")
        _swap_in(staging, folder)
    except ProjectError:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    except OSError as error:
        shutil.rmtree(staging, ignore_errors=True)
        raise ProjectError(f"Cannot save the project to {folder}: {error}") from error
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    report(progress, 1.0, "Project saved")
    return folder


def _swap_in(staging: Path, folder: Path) -> None:
    """Replace ``folder`` by ``staging`` with renames, restoring the old folder on failure."""
    if not folder.exists():
        os.rename(staging, folder)
        return
    ours = _old_layer_files(folder) | {PROJECT_FILE}
    # A fresh, unused name beside the folder for the old project during the swap.
    backup = Path(tempfile.mkdtemp(prefix=f".{folder.name}.previous-", dir=folder.parent))
    backup.rmdir()
    os.rename(folder, backup)
    try:
        os.rename(staging, folder)
    except BaseException:
        os.rename(backup, folder)
        raise
    # The user's own files in the old folder (notes, exports) move into the new one.
    for entry in backup.iterdir():
        if entry.name not in ours and not (folder / entry.name).exists():
            with contextlib.suppress(OSError):
                os.rename(entry, folder / entry.name)
    shutil.rmtree(backup, ignore_errors=True)


# --- loading -----------------------------------------------------------------------------------
def load_project(folder: str | Path, *, progress: ProgressCallback | None = None) -> Project:
    """Open the project saved in ``folder``.

    Parameters
    ----------
    folder
        A folder written by :func:`save_project`.
    progress
        Optional progress callback (one step per layer).

    Returns
    -------
    Project
        The layers in their saved order (with their shift, fields, class names
        and source) and the saved state.

    Raises
    ------
    ProjectError
        If the folder or its ``project.json`` is missing, the JSON is
        malformed, the format version is unknown, or a layer file is missing
        or corrupt.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ProjectError(f"Cannot open project {folder}: the folder does not exist.")
    json_path = folder / PROJECT_FILE
    if not json_path.is_file():
        raise ProjectError(f"Cannot open project {folder}: it has no {PROJECT_FILE}.")
    try:
        document = json.loads(json_path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as error:
        raise ProjectError(f"Cannot open project {folder}: {PROJECT_FILE} is not text.") from error
    except ValueError as error:
        raise ProjectError(
            f"Cannot open project {folder}: {PROJECT_FILE} is not valid JSON ({error})."
        ) from error
    except OSError as error:
        raise ProjectError(f"Cannot open project {folder}: {error}") from error
    if not isinstance(document, dict) or document.get("format") != PROJECT_FORMAT:
        raise ProjectError(
            f"Cannot open project {folder}: {PROJECT_FILE} is not a BuildScan project."
        )
    version = document.get("version")
    if version != PROJECT_VERSION:
        raise ProjectError(
            f"Cannot open project {folder}: format version {version!r} is not supported "
            f"(this BuildScan reads version {PROJECT_VERSION})."
        )
    entries = document.get("layers", [])
    state = document.get("state", {})
    if not isinstance(entries, list) or not isinstance(state, dict):
        raise ProjectError(f"Cannot open project {folder}: {PROJECT_FILE} has a malformed layout.")
    layers = []
    for index, entry in enumerate(entries):
        if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
            raise ProjectError(
                f"Cannot open project {folder}: layer entry {index} in {PROJECT_FILE} is malformed."
            )
        report(progress, index / max(len(entries), 1), f"Loading layer {entry.get('name', index)}")
        path = folder / entry["file"]
        if Path(entry["file"]).name != entry["file"]:
            raise ProjectError(
                f"Cannot open project {folder}: layer file name {entry['file']!r} points outside it."
            )
        if not path.is_file():
            raise ProjectError(f"Cannot open project {folder}: layer file {path.name} is missing.")
        cloud = _read_layer(path, entry.get("source"))
        if isinstance(entry.get("name"), str) and entry["name"] != cloud.name:
            cloud = cloud.replace(name=entry["name"])
        layers.append(cloud)
    report(progress, 1.0, "Project loaded")
    return Project(layers=tuple(layers), state=state)
