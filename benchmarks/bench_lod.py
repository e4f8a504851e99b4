"""Benchmark: the out-of-core level-of-detail view of a 100M-point project (docs/level-of-detail.md).

Generates (once, cached under ``--cache-dir``) a ``--points`` site as a tile store,
tile by tile, never holding it in memory: ground and a building shell per 50 m
tile, classified (ground / building) with an intensity. Each tile's rows are
written in level-of-detail order (:class:`processing.tiled.store.StoreWriter`).
A COPC file of the same site is written from the store when the COPC writer is
available. Then each view runs in a FRESH process (so its memory is its own) in
BuildScan's viewport under the same camera script:

* ``store``: :class:`widgets.stream_view.StreamView` over
  :class:`processing.tiled.store_lod.StoreLodSource` (nodes read on a worker,
  cached within a byte budget);
* ``copc``: the same view over :class:`processing.io.copc.CopcSource`;
* ``peer``: the in-memory path it replaces on a smaller store (``--peer-points``):
  :func:`processing.lod.build_store_lod` (every point read into the GUI process)
  and :class:`widgets.lod_view.LodView`.

The camera script: open and wait for the first picture and the refined view,
drag-orbit, wheel-zoom, fly to three spots, each followed by the refinement at
rest. Measured: the first picture from opening, the GUI process's peak memory
(RSS sampled every 20 ms), every frame's render time while the camera moves, the
longest GUI-thread stall (a 10 ms timer's largest gap between ticks) and the
points drawn.

Budgets: ``--budgets auto`` (default) sizes the moving / still budgets from one
calibration frame (:func:`processing.lod.frame_budget`: frames of about
``MOVING_FRAME_S`` / ``STILL_FRAME_S``); ``fixed`` uses ``MOVING_BUDGET`` /
``STILL_BUDGET``; ``M,S`` gives them. Run under an X server so the viewport is a
real QtInteractor::

    xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/python benchmarks/bench_lod.py
    xvfb-run -a ... .venv/bin/python benchmarks/bench_lod.py --points 5000000   # a quick check

Targets (100M points, this 2-core machine, software GL): first picture < 3 s,
GUI memory < 1.5 GB, frames while moving < 150 ms, no GUI stall > 100 ms. Each is
printed PASS or MISS; the exit status is non-zero only on errors.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: Points per generated 50 m tile (a campaign's tiles hold a few hundred thousand).
TILE_POINTS = 400_000
TILE_SIZE = 50.0
#: Bumped when the generated site changes, so an old cache is not reused.
SITE_VERSION = 1
TARGETS = {
    "first_picture_s": (3.0, "first picture from opening", "s"),
    "peak_rss_mb": (1536.0, "GUI process peak memory", "MB"),
    "frame_max_ms": (150.0, "longest frame while moving", "ms"),
    "stall_max_ms": (100.0, "longest GUI-thread stall", "ms"),
}
RESULT_TAG = "RESULT "


# --- the site, tile by tile ---------------------------------------------------------------
def tile_cloud(ix: int, iy: int, n: int, seed: int = 0):
    """Tile (ix, iy) of the site: ground over the tile and one building shell in it."""
    from processing.cloud import PointCloud

    rng = np.random.default_rng([seed, ix, iy])
    x0, y0 = ix * TILE_SIZE, iy * TILE_SIZE
    w, d, h = rng.uniform(12, 35), rng.uniform(10, 30), rng.uniform(6, 30)
    bx, by = x0 + rng.uniform(2, TILE_SIZE - 2 - w), y0 + rng.uniform(2, TILE_SIZE - 2 - d)
    n_ground = int(0.4 * n)
    points = np.empty((n, 3), dtype=np.float64)
    points[:n_ground, 0] = rng.uniform(x0, x0 + TILE_SIZE, n_ground)
    points[:n_ground, 1] = rng.uniform(y0, y0 + TILE_SIZE, n_ground)
    # Gentle terrain: the same function everywhere, so tiles meet without steps.
    gx, gy = points[:n_ground, 0], points[:n_ground, 1]
    points[:n_ground, 2] = 2.0 * np.sin(gx / 90.0) + 1.5 * np.cos(gy / 70.0)
    rest = n - n_ground
    side = rng.integers(0, 5, rest)
    u, v = rng.random(rest), rng.random(rest)
    px = np.select([side == 0, side == 1], [bx, bx + w], bx + u * w)
    py = np.select([side == 2, side == 3], [by, by + d], by + v * d)
    walls = side < 2
    py[walls] = (by + u * d)[walls]
    base = 2.0 * np.sin(bx / 90.0) + 1.5 * np.cos(by / 70.0)
    points[n_ground:, 0], points[n_ground:, 1] = px, py
    points[n_ground:, 2] = base + np.where(side == 4, h, v * h)
    points += rng.normal(0.0, 0.01, points.shape)
    labels = np.full(n, 6, dtype=np.uint8)
    labels[:n_ground] = 2
    intensity = rng.integers(200, 4000, n).astype(np.uint16)
    return PointCloud(
        points,
        fields={"classification": labels, "intensity": intensity},
        class_names={"classification": {2: "Ground", 6: "Building"}},
        name="bench site",
    )


def site_grid(n_points: int):
    from processing.tiled.tiles import TileGrid

    side = max(int(math.ceil(math.sqrt(n_points / TILE_POINTS))), 1)
    return TileGrid(origin=(0.0, 0.0), tile_size=TILE_SIZE, shape=(side, side))


def generate_store(path: Path, n_points: int, *, seed: int = 0, quiet: bool = False):
    """Write the site as a tile store at ``path`` tile by tile (memory: one tile)."""
    from processing.cloud import PointCloud
    from processing.tiled.store import StoreWriter, TileStore, store_from_cloud

    grid = site_grid(n_points)
    n_tiles = grid.n_tiles
    partial = path.with_name(path.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        # StoreWriter derives a store from another (shift, grid, class names): a
        # one-point store on the same grid stands in for the source.
        one = tile_cloud(0, 0, 1, seed)
        like = store_from_cloud(
            PointCloud(one.points, fields=dict(one.fields), class_names=one.class_names),
            Path(scratch) / "like",
            grid=grid,
        )
        writer = StoreWriter.create(partial)
        written, start = {}, 0
        for k in range(n_tiles):
            ix, iy = k % grid.shape[0], k // grid.shape[0]
            n = n_points // n_tiles + (1 if k < n_points % n_tiles else 0)
            cloud = tile_cloud(ix, iy, n, seed)
            ids = np.arange(start, start + n, dtype=np.uint64)
            written[grid.tile_id(ix, iy)] = writer.write_tile(grid.tile_id(ix, iy), cloud, ids)
            start += n
            if not quiet and (k % 10 == 0 or k == n_tiles - 1):
                print(
                    f"    tile {k + 1}/{n_tiles}  {start:,} points  "
                    f"{time.perf_counter() - started:6.1f} s",
                    flush=True,
                )
        writer.finish(written, like, "bench site")
    shutil.rmtree(path, ignore_errors=True)
    partial.rename(path)
    (path / "bench_site.json").write_text(
        json.dumps({"points": n_points, "seed": seed, "version": SITE_VERSION})
    )
    return TileStore.open(path), time.perf_counter() - started


def cached_store(cache: Path, n_points: int, *, quiet: bool = False) -> tuple[Path, float | None]:
    """The cached store of ``n_points`` (generated when missing); (path, seconds or None)."""
    path = cache / f"store_{n_points}"
    marker = path / "bench_site.json"
    if marker.exists():
        meta = json.loads(marker.read_text())
        if meta.get("points") == n_points and meta.get("version") == SITE_VERSION:
            problem = _lod_problem(path)
            if problem is None:
                return path, None
            if not quiet:
                print(f"  the cached store's level of detail cannot be used ({problem})")
    cache.mkdir(parents=True, exist_ok=True)
    if not quiet:
        print(f"  generating a {n_points:,}-point store in {path} (cached for next runs)")
    _, seconds = generate_store(path, n_points, quiet=quiet)
    return path, seconds


def _lod_problem(path: Path) -> str | None:
    """Why the store at ``path`` cannot stream (written by an older layout), or None."""
    from processing.tiled.store import TileStore
    from processing.tiled.store_lod import lod_problem

    try:
        return lod_problem(TileStore.open(path))
    except Exception as exc:  # noqa: BLE001 - any failure means: write it again
        return str(exc)


def cached_copc(cache: Path, store_path: Path, n_points: int) -> tuple[Path | None, str]:
    """A COPC file of the cached store, written once; (path or None, what happened)."""
    target = cache / f"site_{n_points}.copc.laz"
    if target.exists():
        return target, "cached"
    try:
        from processing.io.copc import write_copc
        from processing.tiled.store import TileStore
    except ImportError as exc:
        return None, f"skipped: no COPC writer here ({exc})"
    started = time.perf_counter()
    try:
        write_copc(TileStore.open(store_path), target)
    except ImportError as exc:
        return None, f"skipped: the COPC writer needs a library that is missing ({exc})"
    return target, f"written in {time.perf_counter() - started:.1f} s"


# --- the child: one view, one camera script -------------------------------------------------
class Probe:
    """Largest gap between ticks of a 10 ms timer on the GUI thread (a stall)."""

    def __init__(self) -> None:
        from PySide6.QtCore import QTimer

        self.timer = QTimer()
        self.timer.setInterval(10)
        self.timer.timeout.connect(self._tick)
        self.last = time.perf_counter()
        self.gap = 0.0
        self.phase = "opening"
        #: Gaps over 100 ms: (end time, seconds, phase), to tell what stalled.
        self.stalls: list[tuple[float, float, str]] = []

    def _tick(self) -> None:
        now = time.perf_counter()
        self.gap = max(self.gap, now - self.last)
        if now - self.last > 0.1:
            self.stalls.append((now, now - self.last, self.phase))
        self.last = now

    def reset(self) -> float:
        gap, self.gap, self.last = self.gap, 0.0, time.perf_counter()
        return gap

    def start(self) -> None:
        self.last = time.perf_counter()
        self.timer.start()


class MemorySampler(threading.Thread):
    """The process's peak resident memory, sampled every 20 ms (psutil)."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        import psutil

        self.process = psutil.Process()
        self.peak = self.process.memory_info().rss
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(0.02):
            self.peak = max(self.peak, self.process.memory_info().rss)


def calibrate(viewport, app, n: int = 300_000) -> dict:
    """Seconds of an empty frame and of a frame of ``n`` points, each rendered and shown."""
    from widgets.cloud_mesh import cloud_polydata

    def frame() -> float:
        times = []
        for _ in range(3):
            viewport.orbit(3.0, 0.0)
            t = time.perf_counter()
            viewport.render_now()
            app.processEvents()  # Qt shows the frame (blit, window composition)
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    empty = frame()
    rng = np.random.default_rng(5)
    points = (rng.random((n, 3)) * [300.0, 200.0, 30.0]).astype(np.float32)
    viewport.show_prepared("calibration", cloud_polydata(points, scalars=points[:, 2]))
    viewport.reset_camera(render=False)
    viewport.render_now()  # upload
    full = frame()
    viewport.remove("calibration")
    app.processEvents()
    return {
        "calibration_points": n,
        "empty_frame_ms": 1e3 * empty,
        "calibration_frame_ms": 1e3 * full,
    }


def budgets_for(spec: str, viewport, app) -> tuple[int, int, dict]:
    from processing.lod import (
        MOVING_BUDGET,
        MOVING_FRAME_S,
        STILL_BUDGET,
        STILL_FRAME_S,
        frame_budget,
    )

    if spec == "fixed":
        return MOVING_BUDGET, STILL_BUDGET, {}
    if spec != "auto":
        moving, still = (int(float(v)) for v in spec.split(","))
        return moving, still, {}
    measured = calibrate(viewport, app)
    n, seconds = measured["calibration_points"], measured["calibration_frame_ms"] / 1e3
    fixed = measured["empty_frame_ms"] / 1e3
    moving = frame_budget(n, seconds, MOVING_FRAME_S, fixed_s=fixed)
    still = frame_budget(n, seconds, STILL_FRAME_S, fixed_s=fixed)
    return moving, still, measured


def run_child(kind: str, path: str, budgets: str, frames: int) -> dict:
    from PySide6.QtCore import QEventLoop, QTimer
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance() or QApplication([])
    from widgets.viewport import Viewport

    memory = MemorySampler()
    memory.start()
    viewport = Viewport()
    viewport.resize(1600, 1000)
    viewport.show()
    for _ in range(5):
        app.processEvents()

    def spin(ms: int) -> None:
        loop = QEventLoop()
        QTimer.singleShot(ms, loop.quit)
        loop.exec()

    moving_budget, still_budget, calibration = budgets_for(budgets, viewport, app)
    # Every render timed, whoever asks for it (flights render through the timer).
    renders: list[tuple[float, float, str | bool]] = []
    state = {"moving": False}
    render_now = viewport.render_now

    def timed_render() -> None:
        t = time.perf_counter()
        render_now()
        renders.append((t, time.perf_counter() - t, state["moving"]))

    viewport.render_now = timed_render
    viewport._render_timer.timeout.disconnect()
    viewport._render_timer.timeout.connect(timed_render)
    probe = Probe()
    probe.start()
    memory_before = memory.process.memory_info().rss
    figures: dict = {"kind": kind, "backend": viewport.backend, **calibration}
    figures.update(moving_budget=moving_budget, still_budget=still_budget)
    failures: list[str] = []

    def wait_until(condition, timeout: float = 120.0) -> bool:
        start = time.perf_counter()
        while not condition():
            if time.perf_counter() - start > timeout:
                return False
            spin(10)
        return True

    t0 = time.perf_counter()
    if kind == "peer":
        view, n_total = open_peer(path, viewport, moving_budget, still_budget, figures, t0)
        first = figures["first_picture_s"]
        busy = lambda: False  # noqa: E731 - the in-memory view refines synchronously
    else:
        view, n_total = open_stream(kind, path, viewport, moving_budget, still_budget)
        view.failed.connect(failures.append)
        view.show(reset_camera=True)
        if not wait_until(lambda: view.n_drawn() > 0 and renders and renders[-1][0] > t0):
            raise RuntimeError(f"no picture within 120 s ({'; '.join(failures)})")
        first = renders[-1][0] + renders[-1][1] - t0
        figures["first_picture_s"] = first
        figures["first_picture_points"] = view.n_drawn()
        busy = lambda: view.is_busy  # noqa: E731
    figures["points"] = n_total
    wait_until(lambda: not busy())
    spin(REFINE_WAIT_MS)
    wait_until(lambda: not busy())
    figures["opened_refined_s"] = time.perf_counter() - t0
    figures["stall_opening_ms"] = 1e3 * probe.reset()
    drawn_moving, drawn_still, refine_s = [], [view.n_drawn()], []

    def rest() -> None:
        phase = probe.phase
        probe.phase = f"refine after {phase}"
        state["moving"] = False
        viewport.end_interaction()
        t = time.perf_counter()
        spin(REFINE_WAIT_MS)
        wait_until(lambda: not busy())
        app.processEvents()
        refine_s.append(time.perf_counter() - t)
        drawn_still.append(view.n_drawn())
        probe.phase = phase

    shown_frames: list[float] = []

    def moving_frame(move) -> None:
        # One frame of a drag: the camera moves, VTK renders, Qt shows the frame.
        t = time.perf_counter()
        move()
        viewport.render_now()
        app.processEvents()
        shown_frames.append(1e3 * (time.perf_counter() - t))
        drawn_moving.append(view.n_drawn())

    # Drag-orbit, wheel-zoom in, three flights, zoom back out.
    probe.phase = "orbit"
    state["moving"] = "drag"
    viewport.begin_interaction()
    for _ in range(frames):
        moving_frame(lambda: viewport.orbit(6.0, 1.5))
    rest()
    probe.phase = "zoom in"
    state["moving"] = "drag"
    for _ in range(max(frames // 2, 1)):
        moving_frame(lambda: (viewport.wheel_interaction(), viewport.zoom(1.25)))
    rest()
    lo, hi = (np.asarray(v, dtype=np.float64) for v in view_bounds(view, kind))
    rng = np.random.default_rng(3)
    for _ in range(3):
        spot = lo + rng.random(3) * (hi - lo)
        spot[2] = lo[2] + 0.3 * (hi[2] - lo[2])
        probe.phase = "flight"
        state["moving"] = "flight"
        viewport.begin_interaction()
        viewport.fly_to(spot, 25.0)
        wait_until(lambda: not viewport.is_flying(), 30.0)
        app.processEvents()
        rest()
    probe.phase = "zoom out"
    state["moving"] = "drag"
    for _ in range(max(frames // 2, 1)):
        moving_frame(lambda: (viewport.wheel_interaction(), viewport.zoom(0.7)))
    rest()

    # Frames while moving: the drag and zoom frames as shown (render + Qt's showing
    # of it), the flights' frames as rendered (the timer drives them; Qt shows each
    # in the next turn of the loop, which the stall probe sees).
    flights = [1e3 * s for t, s, m in renders if m == "flight" and t > t0]
    moving_times = shown_frames + flights
    still_times = [1e3 * s for t, s, m in renders if not m and t > t0]
    figures["render_moving_max_ms"] = max(
        (1e3 * s for t, s, m in renders if m and t > t0), default=None
    )
    memory.stopped.set()
    memory.join()
    figures.update(
        frames_moving=len(moving_times),
        frame_median_ms=statistics.median(moving_times) if moving_times else None,
        frame_max_ms=max(moving_times) if moving_times else None,
        still_frame_max_ms=max(still_times) if still_times else None,
        stall_moving_ms=1e3 * probe.reset(),
        points_drawn_moving_max=max(drawn_moving, default=0),
        points_drawn_still_max=max(drawn_still, default=0),
        refine_median_s=statistics.median(refine_s) if refine_s else None,
        peak_rss_mb=memory.peak / 2**20,
        rss_at_start_mb=memory_before / 2**20,
        failures=failures,
    )
    figures["stall_max_ms"] = max(figures["stall_opening_ms"], figures["stall_moving_ms"])
    # The five longest stalls, each with the longest render that ended inside it.
    worst = []
    for end, gap, phase in sorted(probe.stalls, key=lambda s: -s[1])[:5]:
        inside = [d for t, d, _m in renders if end - gap <= t <= end]
        worst.append(
            {
                "ms": round(1e3 * gap),
                "phase": phase,
                "render_ms": round(1e3 * max(inside, default=0)),
            }
        )
    figures["worst_stalls"] = worst
    cache = getattr(view, "cache", None)
    if cache is not None:
        figures["cache_mb"] = cache.nbytes / 2**20
        figures["cache_nodes"] = cache.n_nodes
    view.close()
    viewport.close()
    return figures


#: Longer than the view's refine delay, so the refinement has started when waited for.
REFINE_WAIT_MS = 250


def open_stream(kind: str, path: str, viewport, moving: int, still: int):
    """The source opened on a thread (as the app's opening job does), the view made here."""
    from widgets.stream_view import StreamView

    def source_of():
        if kind == "store":
            from processing.tiled.store import TileStore
            from processing.tiled.store_lod import StoreLodSource

            return StoreLodSource(TileStore.open(path))
        from processing.io.copc import CopcSource

        return CopcSource(path)

    source = in_thread(source_of)
    view = StreamView(viewport, source, moving_budget=moving, still_budget=still)
    return view, int(source.n_points)


def in_thread(fn):
    """``fn()`` run on a thread while the GUI's event loop keeps turning; its result."""
    from PySide6.QtCore import QEventLoop, QTimer

    result: dict = {}

    def run() -> None:
        try:
            result["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - raised again on the GUI thread
            result["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    while thread.is_alive():
        loop = QEventLoop()
        QTimer.singleShot(10, loop.quit)
        loop.exec()
    if "error" in result:
        raise result["error"]
    return result["value"]


def open_peer(path: str, viewport, moving: int, still: int, figures: dict, t0: float):
    """The in-memory path: every point read into this process, the pyramid built, LodView."""
    from PySide6.QtCore import QEventLoop, QTimer

    from processing.lod import build_store_lod
    from processing.tiled.store import TileStore
    from widgets.lod_view import LodView

    store = TileStore.open(path)
    result: dict = {}

    def build() -> None:  # on a thread, as TiledTool builds it on a worker
        try:
            result["lod"] = build_store_lod(store, preview=lambda p: result.setdefault("p", p))
        except BaseException as exc:  # noqa: BLE001 - reported on the GUI thread
            result["error"] = exc

    thread = threading.Thread(target=build, daemon=True)
    thread.start()
    while "lod" not in result and "error" not in result:
        if "p" in result and "preview_s" not in figures:
            preview = result["p"]
            viewport.show_cloud("preview", preview, scalars=preview[:, 2], reset_camera=True)
            viewport.render_now()
            figures["preview_s"] = time.perf_counter() - t0
        loop = QEventLoop()
        QTimer.singleShot(10, loop.quit)
        loop.exec()
    if "error" in result:
        raise result["error"]
    viewport.remove("preview")
    view = LodView(viewport, result["lod"], moving_budget=moving, still_budget=still)
    view.show(reset_camera="preview_s" not in figures)
    figures["first_lod_picture_s"] = time.perf_counter() - t0
    figures["first_picture_s"] = figures.get("preview_s", figures["first_lod_picture_s"])
    figures["first_picture_points"] = view.n_drawn()
    return view, len(result["lod"])


def view_bounds(view, kind: str):
    if kind == "peer":
        points = view.lod.source
        step = max(len(points) // 100_000, 1)
        sample = np.asarray(points[::step], dtype=np.float64)
        return sample.min(axis=0), sample.max(axis=0)
    return view.source.bounds


# --- the parent -----------------------------------------------------------------------------
def run_view(kind: str, path: Path, args) -> dict:
    command = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        kind,
        "--path",
        str(path),
        "--budgets",
        args.budgets,
        "--frames",
        str(args.frames),
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=args.timeout)
    for line in done.stdout.splitlines():
        if line.startswith(RESULT_TAG):
            return json.loads(line[len(RESULT_TAG) :])
    tail = (done.stderr or done.stdout).strip().splitlines()[-8:]
    return {"kind": kind, "error": " | ".join(tail) or f"exit {done.returncode}"}


def verdicts(figures: dict) -> dict[str, str]:
    out = {}
    for key, (limit, _label, _unit) in TARGETS.items():
        value = figures.get(key)
        out[key] = "n/a" if value is None else ("PASS" if value < limit else "MISS")
    return out


def print_view(title: str, figures: dict) -> None:
    print(f"\n{title}")
    if "error" in figures:
        print(f"  ERROR: {figures['error']}")
        return
    print(
        f"  {figures['points']:,} points; budgets {figures['moving_budget']:,} moving / "
        f"{figures['still_budget']:,} still ({figures['backend']})"
    )
    checks = verdicts(figures)
    for key, (limit, label, unit) in TARGETS.items():
        value = figures.get(key)
        shown = "-" if value is None else f"{value:,.2f}" if unit == "s" else f"{value:,.0f}"
        print(f"  {label:<34} {shown:>9} {unit:<2}  (target < {limit:g} {unit})  {checks[key]}")
    if "preview_s" in figures:
        print(
            f"  {'first LOD picture (after the build)':<34} {figures['first_lod_picture_s']:9.2f} s"
        )
    print(
        f"  {'frames while moving, median':<34} {figures['frame_median_ms'] or 0:9.0f} ms"
        f"  ({figures['frames_moving']} frames)"
    )
    print(
        f"  {'VTK render alone, longest':<34} {figures['render_moving_max_ms'] or 0:9.0f} ms"
        f"  (an empty frame shown: {figures.get('empty_frame_ms', 0):.0f} ms)"
    )
    print(f"  {'longest still frame':<34} {figures['still_frame_max_ms'] or 0:9.0f} ms")
    print(
        f"  {'points drawn, moving / still':<34} {figures['points_drawn_moving_max']:>9,} / "
        f"{figures['points_drawn_still_max']:,}"
    )
    print(f"  {'refinement at rest, median':<34} {figures['refine_median_s'] or 0:9.2f} s")
    if "cache_mb" in figures:
        print(
            f"  {'node cache at the end':<34} {figures['cache_mb']:9.0f} MB "
            f"({figures['cache_nodes']} nodes)"
        )
    for stall in figures.get("worst_stalls", [])[:3]:
        print(
            f"  stall {stall['ms']:5d} ms during {stall['phase']} "
            f"(longest render inside: {stall['render_ms']} ms)"
        )
    for failure in figures.get("failures", []):
        print(f"  view failure: {failure}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000_000)
    parser.add_argument("--peer-points", type=int, default=10_000_000)
    parser.add_argument("--cache-dir", type=Path, default=Path("/tmp/buildscan_bench_lod"))
    parser.add_argument(
        "--views", default="store,copc,peer", help="which views to run (store, copc, peer)"
    )
    parser.add_argument("--budgets", default="auto", help="auto, fixed, or MOVING,STILL")
    parser.add_argument("--frames", type=int, default=16, help="frames of the orbit drag")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per view")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--path", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.child:
        figures = run_child(args.child, args.path, args.budgets, args.frames)
        print(RESULT_TAG + json.dumps(figures), flush=True)
        return 0

    quiet = args.json
    views = [v.strip() for v in args.views.split(",") if v.strip()]
    out: dict = {"points": args.points, "cpus": os.cpu_count()}
    store_path, seconds = cached_store(args.cache_dir, args.points, quiet=quiet)
    if seconds is not None:
        out["generate_s"] = seconds
        # A COPC file of an older site would not be the same project.
        (args.cache_dir / f"site_{args.points}.copc.laz").unlink(missing_ok=True)
    results: dict = {}
    if "store" in views:
        results["store"] = run_view("store", store_path, args)
    if "copc" in views:
        copc, note = cached_copc(args.cache_dir, store_path, args.points)
        out["copc"] = note
        if copc is None:
            results["copc"] = {"kind": "copc", "skipped": note}
        else:
            results["copc"] = run_view("copc", copc, args)
    # The in-memory peer never gets more points than the project itself.
    args.peer_points = min(args.peer_points, args.points)
    if "peer" in views:
        peer_path, _ = cached_store(args.cache_dir, args.peer_points, quiet=quiet)
        results["peer"] = run_view("peer", peer_path, args)
    out["views"] = results
    errors = [k for k, v in results.items() if "error" in v]
    if not quiet:
        print(f"Out-of-core level of detail, {args.points:,}-point project")
        titles = {
            "store": "Tile store, streamed (StoreLodSource + StreamView)",
            "copc": "COPC file, streamed (CopcSource + StreamView)",
            "peer": f"Peer: in-memory LOD of {args.peer_points:,} points (build_store_lod + LodView)",
        }
        for kind, figures in results.items():
            if "skipped" in figures:
                print(f"\n{titles[kind]}\n  {figures['skipped']}")
            else:
                print_view(titles[kind], figures)
    for figures in results.values():
        if "error" not in figures and "skipped" not in figures:
            figures["verdicts"] = verdicts(figures)
    print(json.dumps(out))
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
