"""Output of the registration benchmark: CSV tables and the plots (MCPEI, times, convergence).

The drawing goes into any matplotlib ``Figure``, so the benchmark dialog embeds the
same picture that ``save_benchmark_png`` writes.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from processing.atomic import atomic_output
from processing.errors import InvalidParameterError
from processing.registration.benchmark import (
    MCPEI_COLUMNS,
    RUN_COLUMNS,
    BenchmarkParams,
    BenchmarkResult,
    BenchmarkRun,
    scenario_label,
)


def _csv_value(value: Any) -> Any:
    if isinstance(value, float | np.floating):
        return "" if not math.isfinite(float(value)) else f"{float(value):.9g}"
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    return value


def write_benchmark_csv(result: BenchmarkResult, path: str | Path, table: str = "runs") -> Path:
    """Write one table of the benchmark as CSV, atomically; returns the path.

    ``table`` is "runs" (one row per registration, :data:`RUN_COLUMNS`),
    "mcpei" (one row per scenario, noise and method, :data:`MCPEI_COLUMNS`) or
    "statistics" (one row per pair of methods and metric). Empty cells are NaN.
    """
    target = Path(path)
    if table == "runs":
        columns, rows = RUN_COLUMNS, [run.to_row() for run in result.runs]
    elif table == "mcpei":
        columns, rows = MCPEI_COLUMNS, [row.to_row() for row in result.mcpei]
    elif table == "statistics":
        columns = (
            "scenario",
            "noise",
            "metric",
            "kruskal_h",
            "kruskal_p",
            "a",
            "b",
            "mann_whitney_u",
            "p",
            "p_holm",
        )
        rows = []
        for stat in result.statistics:
            base = {
                "scenario": stat.scenario,
                "noise": stat.noise,
                "metric": stat.test.metric,
                "kruskal_h": stat.test.h,
                "kruskal_p": stat.test.pvalue,
            }
            for pair in stat.test.pairwise or (None,):
                row = dict(base)
                if pair is not None:
                    row.update(
                        a=pair.a,
                        b=pair.b,
                        mann_whitney_u=pair.u,
                        p=pair.pvalue,
                        p_holm=pair.pvalue_adjusted,
                    )
                rows.append(row)
    else:
        raise InvalidParameterError(
            f"Benchmark tables are 'runs', 'mcpei' or 'statistics', got {table!r}."
        )
    with atomic_output(target) as tmp, open(tmp, "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({key: _csv_value(row.get(key, "")) for key in columns})
    return target


def method_colours(methods: tuple[str, ...]) -> dict[str, tuple[float, float, float, float]]:
    """A fixed colour per method (matplotlib's tab10 in the order given)."""
    from matplotlib import colormaps

    palette = colormaps["tab10"]
    return {method: palette(k % 10) for k, method in enumerate(methods)}


def convergence_runs(result: BenchmarkResult, scenario: str | None = None) -> list[BenchmarkRun]:
    """One run per method for the convergence plot: its first delivered run of ``scenario``.

    Default scenario: :func:`convergence_scenario`; noise-free where that was run.
    Methods that delivered no alignment there, or kept no history, are left out.
    """
    params = result.params
    scenario = scenario or convergence_scenario(params)
    noise = "none" if "none" in params.noise else params.noise[0]
    chosen = []
    for method in params.methods:
        for run in result.runs:
            if (
                (run.scenario, run.noise, run.method) == (scenario, noise, method)
                and run.delivered
                and len(run.history_values("rmse"))
            ):
                chosen.append(run)
                break
    return chosen


def convergence_scenario(params: BenchmarkParams) -> str:
    """The scenario whose convergence curves are drawn: the first one that moves the source."""
    moved = [name for name in params.scenarios if name != "baseline"]
    return (moved or list(params.scenarios))[0]


def _log_axis(axes) -> None:
    """A log y axis labelled with plain numbers (0.2, 1, 5), not powers of ten."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axes.set_yscale("log")
    axes.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    axes.yaxis.set_major_formatter(FuncFormatter(lambda value, _pos: f"{value:g}"))
    axes.yaxis.set_minor_formatter(NullFormatter())


def draw_benchmark(figure, result: BenchmarkResult, *, scenario: str | None = None) -> None:
    """Draw the benchmark into a matplotlib ``Figure`` (cleared first).

    Top: MCPEI per (scenario, noise) with one bar per method. Bottom left:
    box plots of the registration time per method over its runs that
    delivered an alignment. Bottom
    right: the per-iteration RMSE of one run per method (the first delivered
    run of ``scenario``, default the first scenario that moves the source),
    the ICP-style convergence curves.
    The same function draws the PNG and the GUI's embedded canvas.
    """
    figure.clear()
    # Constrained layout re-fits the labels on every draw, so an embedded canvas that the
    # user resizes keeps its axis labels (tight_layout fits only the size it was called at).
    figure.set_layout_engine("constrained")
    params = result.params
    methods = params.methods
    colours = method_colours(methods)
    grid = figure.add_gridspec(2, 2, height_ratios=(1.1, 1.0))
    ax_mcpei = figure.add_subplot(grid[0, :])
    ax_time = figure.add_subplot(grid[1, 0])
    ax_conv = figure.add_subplot(grid[1, 1])

    table = result.mcpei_table()
    groups = [(s, n) for s in params.scenarios for n in params.noise if (s, n) in table]
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(groups))
    for k, method in enumerate(methods):
        heights = [table[g].get(method, math.nan) for g in groups]
        ax_mcpei.bar(
            x - 0.4 + width * (k + 0.5), heights, width, label=method, color=colours[method]
        )
    ax_mcpei.set_xticks(x)
    ax_mcpei.set_xticklabels([f"{scenario_label(s)}\n{n}" for s, n in groups])
    # Headroom above 1 keeps the legend clear of the bars.
    ax_mcpei.set_ylim(0.0, 1.2)
    ax_mcpei.set_yticks(np.linspace(0.0, 1.0, 6))
    ax_mcpei.set_ylabel("MCPEI")
    ax_mcpei.set_title("MCPEI per scenario (higher is better)")
    ax_mcpei.grid(axis="y", alpha=0.3)
    ax_mcpei.legend(loc="upper center", ncol=min(len(methods), 9), fontsize="small")

    # Runs that delivered no alignment are left out: a quick failure is not a fast method.
    samples = [[r.seconds for r in result.runs if r.method == m and r.delivered] for m in methods]
    boxes = ax_time.boxplot(samples, patch_artist=True)
    for patch, method in zip(boxes["boxes"], methods, strict=True):
        patch.set_facecolor(colours[method])
        patch.set_alpha(0.7)
    ax_time.set_xticks(np.arange(1, len(methods) + 1))
    ax_time.set_xticklabels(methods, rotation=20)
    ax_time.set_ylabel("time (s)")
    ax_time.set_title("Registration time (runs that aligned)")
    pooled = [t for sample in samples for t in sample]
    if pooled and min(pooled) > 0 and max(pooled) > 20 * min(pooled):
        _log_axis(ax_time)
    ax_time.grid(axis="y", alpha=0.3)

    chosen = convergence_runs(result, scenario)
    for run in chosen:
        values = run.history_values("rmse")
        ax_conv.plot(
            np.arange(1, len(values) + 1), values, color=colours[run.method], label=run.method
        )
    shown = scenario or convergence_scenario(params)
    ax_conv.set_title(f"Convergence, {scenario_label(shown)}")
    ax_conv.set_xlabel("iteration")
    ax_conv.set_ylabel("RMSE")
    if chosen:
        positive = np.concatenate([r.history_values("rmse") for r in chosen])
        if np.isfinite(positive).any() and np.nanmin(positive) > 0:
            _log_axis(ax_conv)
        ax_conv.legend(fontsize="small")
    else:
        ax_conv.text(
            0.5,
            0.5,
            "no per-iteration history",
            ha="center",
            va="center",
            transform=ax_conv.transAxes,
        )
    ax_conv.grid(alpha=0.3)


def save_benchmark_png(
    result: BenchmarkResult,
    path: str | Path,
    *,
    size: tuple[float, float] = (11.0, 8.0),
    dpi: int = 110,
    scenario: str | None = None,
) -> Path:
    """Draw the benchmark (:func:`draw_benchmark`) into a PNG file, atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(figure)
    draw_benchmark(figure, result, scenario=scenario)
    target = Path(path)
    with atomic_output(target) as tmp:
        figure.savefig(tmp, format="png", dpi=dpi)
    return target
