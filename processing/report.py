"""Reports of a risk analysis: the object table as CSV, and a self-contained HTML page.

The HTML report is one file a safety director can mail or open offline: the
summary, the threshold settings, the distance histogram (drawn with
matplotlib's Agg backend, no display needed), the screenshots the caller
hands in and the object table, images embedded as base64 PNG. Both files
are written atomically (:func:`processing.atomic.atomic_output`).

Examples
--------
>>> write_objects_csv(analysis, "objects.csv")  # doctest: +SKIP
>>> write_html_report(analysis, "report.html", distance_map=dmap)  # doctest: +SKIP
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from processing.atomic import atomic_output
from processing.errors import InvalidParameterError
from processing.risk import (
    BAND_COLOURS,
    BAND_DANGER,
    BAND_NAMES,
    OBJECT_COLUMNS,
    RiskAnalysis,
    band_colours,
    distance_histogram,
)

if TYPE_CHECKING:
    from processing.distance import DistanceMap

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_LEVEL_COLOURS = {
    "high": BAND_COLOURS[BAND_DANGER],
    "medium": BAND_COLOURS[1],
    "low": BAND_COLOURS[0],
}


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "nan")
    return str(value)


def write_objects_csv(analysis: RiskAnalysis, path: str | Path) -> Path:
    """Write the objects, one row each (columns :data:`processing.risk.OBJECT_COLUMNS`).

    Floats are written exactly (``repr``); an infinite distance (beyond the search radius
    of a cloud reference) is ``inf``; an object without class has an empty class code.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    ScanWriteError
        The folder is missing or refuses the write; an existing file is untouched.
    """
    target = Path(path)
    with atomic_output(target) as tmp, open(tmp, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(OBJECT_COLUMNS)
        for item in analysis.objects:
            row = item.to_row()
            writer.writerow([_cell(row[column]) for column in OBJECT_COLUMNS])
    return target


def histogram_png(distance: np.ndarray, analysis: RiskAnalysis, *, bins: int = 50) -> bytes:
    """PNG of the distance histogram, bars coloured by band, thresholds marked."""
    # A bare Figure renders through Agg (savefig picks the PNG canvas): no pyplot, no global
    # backend switch, no display, safe in a worker thread of the GUI.
    from matplotlib.figure import Figure

    values = np.abs(np.asarray(distance, dtype=np.float64))
    counts, edges = distance_histogram(values, bins=bins)
    thresholds = analysis.thresholds
    centres = (edges[:-1] + edges[1:]) / 2
    colours = (
        np.where(
            centres[:, None] < thresholds.caution,
            np.array(BAND_COLOURS[0]),
            np.where(
                centres[:, None] < thresholds.danger,
                np.array(BAND_COLOURS[1]),
                np.array(BAND_COLOURS[2]),
            ),
        )
        / 255.0
    )
    figure = Figure(figsize=(7, 3.2), dpi=100)
    axes = figure.add_subplot()
    axes.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color=colours)
    for value, label in ((thresholds.caution, "caution"), (thresholds.danger, "danger")):
        if edges[0] <= value <= edges[-1]:
            axes.axvline(value, color="black", linestyle="--", linewidth=1)
            axes.annotate(
                label,
                (value, 1),
                xycoords=("data", "axes fraction"),
                xytext=(3, -3),
                textcoords="offset points",
                va="top",
                rotation=90,
            )
    axes.set_xlabel("distance to design (m)")
    axes.set_ylabel("points")
    if counts.max(initial=0) > 0:
        axes.set_yscale("log")
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()


def plan_views_png(
    points: np.ndarray,
    bands: np.ndarray,
    *,
    max_points: int = 150_000,
    rng: int = 0,
) -> list[bytes]:
    """Plan and two elevations of the scan coloured by safety band, as PNGs.

    The report's "views" when no 3-D viewport is at hand (the command line): a
    scatter of at most ``max_points`` points per view, danger drawn last so it is
    never hidden behind safe points, equal axes in scene units.
    """
    from matplotlib.figure import Figure

    points = np.asarray(points, dtype=np.float64)
    bands = np.asarray(bands)
    index = np.arange(len(points))
    if len(index) > max_points:
        index = np.sort(np.random.default_rng(rng).choice(len(points), max_points, replace=False))
    index = index[np.argsort(bands[index], kind="stable")]
    colours = band_colours(bands[index]) / 255.0
    views = []
    for title, (a, b), labels in (
        ("Plan (from above)", (0, 1), ("x (local, m)", "y (local, m)")),
        ("Elevation (from the south)", (0, 2), ("x (local, m)", "z (m)")),
        ("Elevation (from the east)", (1, 2), ("y (local, m)", "z (m)")),
    ):
        figure = Figure(figsize=(7, 4), dpi=100)
        axes = figure.add_subplot()
        axes.scatter(points[index, a], points[index, b], c=colours, s=0.5, linewidths=0)
        axes.set_aspect("equal", adjustable="datalim")
        axes.set_title(title)
        axes.set_xlabel(labels[0])
        axes.set_ylabel(labels[1])
        figure.tight_layout()
        buffer = io.BytesIO()
        figure.savefig(buffer, format="png")
        views.append(buffer.getvalue())
    return views


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _number(value: Any) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "∞" if value > 0 else "–"
        return f"{value:.3f}"
    return html.escape(str(value))


def _table(rows: list[dict[str, Any]]) -> str:
    head = "".join(f"<th>{html.escape(column)}</th>" for column in OBJECT_COLUMNS)
    body = []
    for row in rows:
        colour = _LEVEL_COLOURS.get(row["risk_level"], (255, 255, 255))
        cells = "".join(
            f"<td>{'' if row[c] is None else _number(row[c])}</td>" for c in OBJECT_COLUMNS
        )
        body.append(
            f'<tr class="object" data-id="{row["id"]}" '
            f'style="border-left: 6px solid rgb{colour}">{cells}</tr>'
        )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _definition_list(items: Mapping[str, Any]) -> str:
    entries = "".join(
        f"<dt>{html.escape(str(key))}</dt><dd>{_number(value)}</dd>" for key, value in items.items()
    )
    return f"<dl>{entries}</dl>"


_STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; }
table { border-collapse: collapse; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: right; }
th { background: #eee; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.2em 1em; }
dt { font-weight: bold; }
img { max-width: 100%; border: 1px solid #ccc; margin: 0.3em; }
.band { display: inline-block; padding: 0.2em 0.6em; color: white; margin-right: 0.5em; }
"""


def write_html_report(
    analysis: RiskAnalysis,
    path: str | Path,
    *,
    distance_map: DistanceMap,
    title: str = "",
    screenshots: Sequence[bytes] = (),
    settings: Mapping[str, Any] | None = None,
) -> Path:
    """Write a self-contained HTML report of a risk analysis.

    Parameters
    ----------
    analysis
        From :func:`processing.risk.find_risk_objects`.
    path
        Target ``.html`` file.
    distance_map
        The distance map the analysis used (for the histogram).
    title
        Page title (default "Risk distance map").
    screenshots
        PNG images (bytes) of views of the site, embedded in order.
    settings
        Further settings to list with the thresholds (scan, model, signed, ...).

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    InvalidParameterError
        A screenshot is not PNG data.
    ScanWriteError
        The folder is missing or refuses the write; an existing file is untouched.
    """
    for number, shot in enumerate(screenshots, start=1):
        if not isinstance(shot, bytes | bytearray) or not bytes(shot).startswith(_PNG_SIGNATURE):
            raise InvalidParameterError(f"Screenshot {number} is not a PNG image.")
    target = Path(path)
    title = title or "Risk distance map"
    thresholds = analysis.thresholds
    shown_settings = {
        "caution threshold (m)": thresholds.caution,
        "danger threshold (m)": thresholds.danger,
    }
    shown_settings.update(dict(settings or {}))
    total = sum(analysis.bands.values()) or 1
    bands = "".join(
        f'<span class="band" style="background: rgb{BAND_COLOURS[code]}">'
        f"{html.escape(name)}: {analysis.bands.get(name, 0):,} points "
        f"({100.0 * analysis.bands.get(name, 0) / total:.1f} %)</span>"
        for code, name in BAND_NAMES.items()
    )
    histogram = _img(histogram_png(distance_map.distance, analysis), "distance histogram")
    shots = "".join(
        _img(bytes(shot), f"view {number}") for number, shot in enumerate(screenshots, start=1)
    )
    rows = [item.to_row() for item in analysis.objects]
    stamp = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{_STYLE}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<p>Written {stamp} by BuildScan.</p>
<h2>Summary</h2>
{_definition_list(analysis.summary)}
<p>{bands}</p>
<h2>Threshold settings</h2>
{_definition_list(shown_settings)}
<h2>Distance histogram</h2>
{histogram}
<h2>Views</h2>
{shots or "<p>No views were captured.</p>"}
<h2>Objects ({len(rows)}, highest risk first)</h2>
{_table(rows) if rows else "<p>No object stands off the design.</p>"}
</body></html>
"""
    # atomic_output turns a file-system refusal into ScanWriteError.
    with atomic_output(target) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return target
