"""The streamed LOD view: first picture, refinement, stale results, recolouring, errors, close."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from processing.errors import ScanReadError
from processing.lodstream.nodes import LodNodes, MemorySource
from widgets.stream_view import Prepared, StreamView, class_lookup

GRID = 4  # tiles per side
COARSE, FINE = 400, 3_600  # points per tile at level 0 and level 1
SIDE = 100.0


def grid_source(**kwargs) -> MemorySource:
    """GRID x GRID tiles of 100/GRID m, two levels each (a coarse root, a fine child)."""
    rng = np.random.default_rng(3)
    size = SIDE / GRID
    lo, hi, count, spacing, parent, blocks = [], [], [], [], [], []
    for ix in range(GRID):
        for iy in range(GRID):
            base = np.array([ix * size, iy * size, 0.0])
            top = base + [size, size, 10.0]
            root = len(count)
            for level, n in enumerate((COARSE, FINE)):
                lo.append(base)
                hi.append(top)
                count.append(n)
                spacing.append(size / np.sqrt(COARSE) / (3.0**level))
                parent.append(-1 if level == 0 else root)
                blocks.append(base + rng.random((n, 3)) * [size, size, 10.0])
    points = np.concatenate(blocks)
    offsets = np.concatenate(([0], np.cumsum(count)))
    nodes = LodNodes(np.array(lo), np.array(hi), count, spacing, parent, prefix_ok=True)
    n = len(points)
    values = {
        "intensity": np.arange(n, dtype=np.float32),
        "classification": (np.arange(n) % 3).astype(np.uint8),
        "rgb": np.tile(np.array([[255, 0, 0]], dtype=np.uint8), (n, 1)),
    }
    return MemorySource(
        nodes, points.astype(np.float32), np.arange(n), offsets, values, name="grid", **kwargs
    )


class GatedSource:
    """A source whose reads wait for ``gate`` (a slow disk) or fail once ``broken`` is set."""

    def __init__(self, inner: MemorySource) -> None:
        self.inner = inner
        self.gate = threading.Event()
        self.gate.set()
        self.reading = threading.Event()
        self.broken = False
        self.closed = False
        self.reads = 0
        for name in ("name", "path", "shift", "bounds", "nodes", "fields", "class_names"):
            setattr(self, name, getattr(inner, name))

    @property
    def n_points(self) -> int:
        return self.inner.n_points

    def read(self, requests, fields=()):
        self.reading.set()
        assert self.gate.wait(30)
        self.reads += 1
        if self.broken:
            raise ScanReadError(self.path, f"node {requests[0][0]} is damaged.")
        return self.inner.read(requests, fields)

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def viewport(qtbot):
    from widgets.viewport import Viewport

    view = Viewport()
    qtbot.addWidget(view)
    view.resize(480, 360)
    view.show()
    qtbot.waitExposed(view)
    yield view
    view.close()


@pytest.fixture
def calls(viewport, monkeypatch):
    """Counts of the viewport's mesh swaps and in-place recolourings, by key."""
    seen = {"show_prepared": [], "set_scalars": []}
    for name in seen:
        original = getattr(viewport, name)

        def record(key, *args, _name=name, _original=original, **kwargs):
            seen[_name].append(key)
            return _original(key, *args, **kwargs)

        monkeypatch.setattr(viewport, name, record)
    return seen


def settle(qtbot, view: StreamView, timeout: int = 20_000) -> None:
    qtbot.waitUntil(lambda: not view.is_busy, timeout=timeout)


def make_view(viewport, source, **kwargs) -> StreamView:
    kwargs.setdefault("moving_budget", 4_000)
    kwargs.setdefault("still_budget", 30_000)
    return StreamView(viewport, source, "grid", **kwargs)


def test_the_first_picture_is_the_coarse_set_then_the_view_refines(qtbot, viewport, calls):
    source = GatedSource(grid_source())
    view = make_view(viewport, source)
    drawn = []
    view.drawn.connect(lambda n, total: drawn.append((n, total)))
    source.gate.clear()  # the disk is slow: the GUI thread does not wait for it
    view.show(reset_camera=True)
    assert view.is_busy and not viewport.has_cloud(view.coarse_key)
    source.gate.set()
    qtbot.waitUntil(lambda: viewport.has_cloud(view.coarse_key), timeout=10_000)
    # The first picture: the uniform coarse set (every tile's root), framed.
    assert calls["show_prepared"][0] == view.coarse_key
    assert 0 < viewport.n_points_shown(view.coarse_key) <= 4_000
    settle(qtbot, view)
    assert viewport.is_visible(view.fine_key) and not viewport.is_visible(view.coarse_key)
    assert 4_000 < view.n_drawn() <= 30_000
    assert drawn and drawn[-1] == (view.n_drawn(), source.n_points)
    assert viewport.screenshot().std() > 5  # the points are on screen


def test_a_drag_shows_the_coarse_set_and_the_camera_at_rest_refines_the_new_view(
    qtbot, viewport, calls
):
    view = make_view(viewport, grid_source())
    view.show(reset_camera=True)
    settle(qtbot, view)
    fine_before = view.fine.requests
    viewport.begin_interaction()
    assert viewport.is_visible(view.coarse_key) and not viewport.is_visible(view.fine_key)
    assert 0 < view.n_drawn() <= 4_000
    # Fly close to one corner: the far tiles leave the frustum or need less detail.
    viewport.zoom(6.0)
    viewport.pan(-150.0, 100.0)
    viewport.end_interaction()
    qtbot.waitUntil(
        lambda: view.fine is not None and view.fine.requests != fine_before, timeout=5_000
    )
    settle(qtbot, view)
    assert viewport.is_visible(view.fine_key)
    assert view.n_drawn() == viewport.n_points_shown(view.fine_key) <= 30_000


def test_results_of_an_overtaken_request_are_dropped(qtbot, viewport, calls):
    source = GatedSource(grid_source())
    view = make_view(viewport, source)
    view.show()
    settle(qtbot, view)
    shown = len(calls["show_prepared"])
    view.cache.clear()
    source.gate.clear()
    source.reading.clear()
    view.set_budgets(1_000, 2_000)  # this job blocks in its read ...
    assert source.reading.wait(10)
    view.set_budgets(3_000, 12_000)  # ... and is overtaken by this one
    source.gate.set()
    settle(qtbot, view)
    assert viewport.n_points_shown(view.fine_key) > 2_000  # only the second request's sets
    assert len(calls["show_prepared"]) - shown <= 2
    # A result that comes back late (an older generation) never reaches the screen.
    before = viewport.n_points_shown(view.fine_key)
    late = Prepared(view._generation - 1, view.fine_key, mesh=None, scalars=np.zeros(3))
    view._on_prepared(late)
    assert viewport.n_points_shown(view.fine_key) == before
    assert calls["set_scalars"] == []


def test_a_new_field_recolours_in_place_without_rebuilding_the_points(qtbot, viewport, calls):
    source = grid_source()
    view = make_view(viewport, source)
    view.show()
    settle(qtbot, view)
    swaps = len(calls["show_prepared"])
    view.set_field("intensity", title="Intensity", cmap="gray")
    settle(qtbot, view)
    assert len(calls["show_prepared"]) == swaps  # no geometry rebuilt
    assert set(calls["set_scalars"]) == {view.coarse_key, view.fine_key}
    mesh = viewport._entries[view.fine_key]["mesh"]
    values = np.asarray(mesh.point_data["values"])
    # Intensity is the point's index here: the drawn points' own values, in their order.
    points = np.asarray(mesh.points)
    assert np.allclose(source.points[values.astype(np.int64)], points, atol=1e-4)
    lo, hi = view._clims["intensity"]
    assert 0 <= lo < hi <= source.n_points

    # Class colours through a lookup; hiding a class takes its points out (a rebuild).
    lookup = class_lookup({0: (255, 0, 0), 1: (0, 255, 0), 2: (0, 0, 255)})
    view.set_class_colours("classification", lookup)
    settle(qtbot, view)
    assert len(calls["show_prepared"]) == swaps
    rgb = np.asarray(viewport._entries[view.fine_key]["mesh"].point_data["rgb"])
    assert {tuple(c) for c in rgb} == {(255, 0, 0), (0, 255, 0), (0, 0, 255)}
    n_all = viewport.n_points_shown(view.fine_key)
    view.set_hidden_classes({1})
    settle(qtbot, view)
    rgb = np.asarray(viewport._entries[view.fine_key]["mesh"].point_data["rgb"])
    assert (0, 255, 0) not in {tuple(c) for c in rgb}
    assert 0.6 * n_all < viewport.n_points_shown(view.fine_key) < 0.7 * n_all

    view.set_field("rgb")  # a colour field is drawn as its colours
    settle(qtbot, view)
    rgb = np.asarray(viewport._entries[view.fine_key]["mesh"].point_data["rgb"])
    assert (rgb == [255, 0, 0]).all()
    with pytest.raises(ValueError, match="no field 'nope'"):
        view.set_field("nope")


def test_a_read_error_is_reported_and_the_view_keeps_what_it_has(qtbot, viewport):
    source = GatedSource(grid_source())
    view = make_view(viewport, source)
    view.show()
    settle(qtbot, view)
    before = view.n_drawn()
    source.broken = True
    with qtbot.waitSignal(view.failed, timeout=10_000) as caught:
        view.set_field("intensity")  # a field not read yet: the nodes are read again
    assert "node" in caught.args[0] and "damaged" in caught.args[0]
    settle(qtbot, view)
    assert view.n_drawn() == before > 0


def test_closing_during_a_read_is_safe_and_closes_the_source(qtbot, viewport):
    source = GatedSource(grid_source())
    view = make_view(viewport, source)
    source.gate.clear()
    view.show()
    assert source.reading.wait(10)
    view.close()
    view.close()  # twice is fine
    source.gate.set()
    qtbot.waitUntil(lambda: source.closed, timeout=10_000)
    qtbot.wait(100)  # the late result (if any) is delivered and ignored
    assert not viewport.has_cloud(view.coarse_key) and not viewport.has_cloud(view.fine_key)


def test_the_offset_moves_the_points_into_the_viewports_frame(qtbot, viewport):
    offset = np.array([1000.0, -500.0, 20.0])
    view = make_view(viewport, grid_source(), offset=offset)
    view.show(reset_camera=True)
    settle(qtbot, view)
    points = np.asarray(viewport._entries[view.fine_key]["mesh"].points)
    assert points[:, 0].min() >= 1000.0 - 1e-3 and points[:, 1].max() <= -400.0 + 1e-3
    # The camera goes back into the source's frame for the selection.
    camera = view.camera()
    assert np.allclose(camera.position, viewport.camera_view()["position"] - offset)


def test_an_adaptive_view_draws_what_a_slow_renderer_shows_in_a_short_frame(qtbot, viewport):
    view = make_view(
        viewport, grid_source(), moving_budget=400_000, still_budget=600_000, adaptive=True
    )
    view.show(reset_camera=True)
    settle(qtbot, view)

    def measured(fixed: float, per_point: float) -> None:
        # 24 frames: the fit's whole memory (the test's own quick renders barely count).
        for _ in range(3):
            for n in (0, 10_000, 40_000, 80_000) * 6:
                viewport.last_frame = (n, fixed + per_point * n)
                viewport.rendered.emit()
            view.refine()  # each refinement moves a budget by at most a factor of 2
            settle(qtbot, view)

    measured(0.02, 1e-7)  # 70 ms frames hold 500k points: the limit given wins
    assert view.moving_budget == 400_000
    measured(0.02, 1e-6)  # ten times slower a point: 50k points
    assert 50_000 <= view.moving_budget <= 100_000
    assert view.still_budget >= view.moving_budget  # at rest never sparser than moving
    assert viewport.n_points_shown(view.fine_key) <= view.still_budget
    view.set_budgets(10_000, 20_000)  # the user's limits win over the fit
    settle(qtbot, view)
    assert view.moving_budget <= 10_000 and view.still_budget <= 20_000
    view.close()
