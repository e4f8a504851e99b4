"""What BuildScan remembers between runs (QSettings, INI format).

Everything goes through :class:`AppSettings`, which always uses the INI format
in the user scope, so tests redirect it with ``QSettings.setPath`` (or pass an
explicit file) and never touch the user's real settings.
"""

from __future__ import annotations

import json
from pathlib import Path

from PySide6.QtCore import QByteArray, QSettings

from app.parameters import SECTIONS, default_settings, settings_from_json, settings_to_json

ORGANISATION = "BuildScan"
APPLICATION = "BuildScan"
MAX_RECENT_FILES = 10


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(c) for c in rgb))


def _parse_hex(text: str) -> tuple[int, int, int] | None:
    text = str(text).strip().lstrip("#")
    if len(text) != 6:
        return None
    try:
        return int(text[0:2], 16), int(text[2:4], 16), int(text[4:6], 16)
    except ValueError:
        return None


class SettingsProblem(Exception):
    """A saved setting this version refuses (the message names its key)."""


class AppSettings:
    """Typed access to the window geometry, folders, recent files, parameters and colours.

    Parameters
    ----------
    path
        An INI file to use instead of the per-user default (tests, portable installs).
    """

    def __init__(self, path: str | Path | None = None) -> None:
        if path is None:
            self._qsettings = QSettings(
                QSettings.Format.IniFormat, QSettings.Scope.UserScope, ORGANISATION, APPLICATION
            )
        else:
            self._qsettings = QSettings(str(path), QSettings.Format.IniFormat)
        #: What :meth:`parameters` refused when it last read them (messages naming the key).
        self.problems: list[str] = []

    @property
    def file_name(self) -> str:
        return self._qsettings.fileName()

    def sync(self) -> None:
        self._qsettings.sync()

    # window -------------------------------------------------------------------------
    def geometry(self) -> QByteArray | None:
        value = self._qsettings.value("window/geometry")
        return value if isinstance(value, QByteArray) else None

    def window_state(self) -> QByteArray | None:
        value = self._qsettings.value("window/state")
        return value if isinstance(value, QByteArray) else None

    def set_window(self, geometry: QByteArray, state: QByteArray) -> None:
        self._qsettings.setValue("window/geometry", geometry)
        self._qsettings.setValue("window/state", state)

    # folders and files ------------------------------------------------------------
    def last_folder(self) -> str:
        return str(self._qsettings.value("files/last_folder", str(Path.home())))

    def set_last_folder(self, folder: str | Path) -> None:
        self._qsettings.setValue("files/last_folder", str(folder))

    def recent_files(self) -> list[str]:
        text = self._qsettings.value("files/recent", "[]")
        try:
            files = json.loads(str(text))
        except json.JSONDecodeError:
            return []
        return [str(f) for f in files if isinstance(f, str)][:MAX_RECENT_FILES]

    def add_recent_file(self, path: str | Path) -> list[str]:
        path = str(Path(path).resolve())
        files = [path] + [f for f in self.recent_files() if f != path]
        files = files[:MAX_RECENT_FILES]
        self._qsettings.setValue("files/recent", json.dumps(files))
        return files

    def remove_recent_file(self, path: str | Path) -> list[str]:
        """Drop ``path`` from the recent files (it was moved or deleted); returns the list."""
        path = str(Path(path).resolve())
        files = [f for f in self.recent_files() if f != path]
        self._qsettings.setValue("files/recent", json.dumps(files))
        return files

    def clear_recent_files(self) -> None:
        self._qsettings.setValue("files/recent", "[]")

    # parameters -------------------------------------------------------------------
    def parameters(self) -> dict:
        """Every saved section as its dataclass (app.parameters.SECTIONS), defaults elsewhere.

        A damaged value must not stop the window from opening: a section whose saved
        value is refused keeps its defaults, and :attr:`problems` says why, naming the
        key (``Settings: 'parameters' ransac.max_planes is 'x', expected a whole number``).
        """
        self.problems = []
        text = self._qsettings.value("parameters/json", "{}")
        try:
            values = json.loads(str(text))
        except json.JSONDecodeError:
            self.problems.append("Settings: the saved parameters are not JSON; defaults are used.")
            return default_settings()
        if not isinstance(values, dict):
            values = {}
        sections = default_settings()
        for section, saved in values.items():
            if section not in SECTIONS:
                continue
            try:
                sections[section] = settings_from_json(section, saved, SettingsProblem)
            except SettingsProblem as problem:
                self.problems.append(f"Settings: {problem}; its defaults are used.")
        return sections

    def params(self, section: str):
        """One saved section as its dataclass (see :meth:`parameters`)."""
        return self.parameters()[section]

    def set_parameters(self, parameters: dict) -> None:
        """Save sections: dataclass instances or their JSON forms (``SessionState.all_parameters``)."""
        current = {section: settings_to_json(value) for section, value in self.parameters().items()}
        for section, value in parameters.items():
            if section in SECTIONS:
                current[section] = value if isinstance(value, dict) else settings_to_json(value)
        self._qsettings.setValue("parameters/json", json.dumps(current))

    def set_params(self, section: str, instance) -> None:
        """Save one section's dataclass."""
        self.set_parameters({section: instance})

    # class colours, keyed by class name so "Wall" keeps its colour in every layer ----
    @staticmethod
    def _colour_key(name: str) -> str:
        # QSettings treats "/" and "\" as group separators.
        safe = name.replace("/", "_").replace("\\", "_")
        return f"class_colours/{safe}"

    def class_colour(self, name: str) -> tuple[int, int, int] | None:
        value = self._qsettings.value(self._colour_key(name))
        return _parse_hex(value) if value is not None else None

    def set_class_colour(self, name: str, rgb: tuple[int, int, int]) -> None:
        self._qsettings.setValue(self._colour_key(name), _hex(rgb))

    def point_size(self, default: float) -> float:
        try:
            return float(self._qsettings.value("view/point_size", default))
        except (TypeError, ValueError):
            return default

    def set_point_size(self, size: float) -> None:
        self._qsettings.setValue("view/point_size", float(size))

    # tiled projects on Dask (docs/tiling.md) ---------------------------------------
    def large_file_points(self, default: int = 20_000_000) -> int:
        """Point count above which opening a file offers a tiled import (default 20M points)."""
        try:
            return max(int(self._qsettings.value("tiles/large_file_points", default)), 1)
        except (TypeError, ValueError):
            return default

    def set_large_file_points(self, points: int) -> None:
        self._qsettings.setValue("tiles/large_file_points", int(points))

    def lod_cache_bytes(self, default: int = 1 << 30) -> int:
        """Memory the streamed level-of-detail view may keep of read nodes (default 1 GiB)."""
        try:
            return max(int(self._qsettings.value("tiles/lod_cache_bytes", default)), 0)
        except (TypeError, ValueError):
            return default

    def set_lod_cache_bytes(self, n_bytes: int) -> None:
        self._qsettings.setValue("tiles/lod_cache_bytes", int(n_bytes))

    def cluster(self) -> dict:
        """Where tiled work runs: ``{"mode": "local"|"scheduler", "workers", "scheduler", "tile_size"}``."""
        text = self._qsettings.value("tiles/cluster", "{}")
        try:
            values = json.loads(str(text))
        except json.JSONDecodeError:
            values = {}
        values = values if isinstance(values, dict) else {}
        mode = values.get("mode") if values.get("mode") in ("local", "scheduler") else "local"
        try:
            workers = max(int(values.get("workers", 2)), 1)
            tile_size = max(float(values.get("tile_size", 50.0)), 0.1)
        except (TypeError, ValueError):
            workers, tile_size = 2, 50.0
        return {
            "mode": mode,
            "workers": workers,
            "scheduler": str(values.get("scheduler", "")),
            "tile_size": tile_size,
        }

    def set_cluster(self, values: dict) -> None:
        current = self.cluster()
        current.update({k: v for k, v in values.items() if k in current})
        self._qsettings.setValue("tiles/cluster", json.dumps(current))
