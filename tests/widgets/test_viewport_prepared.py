"""Clouds built off the GUI thread (cloud_polydata + show_prepared) and recolouring in place."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from widgets.cloud_mesh import RGB_ARRAY, VALUES_ARRAY, cloud_polydata, colour_mode
from widgets.viewport import Viewport

RED, BLUE, GREEN = (230, 20, 20), (20, 40, 230), (20, 200, 40)


@pytest.fixture(params=["default", "offscreen"])
def viewport(request, qtbot):
    view = Viewport(off_screen=True if request.param == "offscreen" else None)
    qtbot.addWidget(view)
    view.resize(480, 360)
    view.show()
    qtbot.waitExposed(view)
    yield view
    view.close()


def block(n: int = 20_000) -> np.ndarray:
    return (np.random.default_rng(1).random((n, 3)) * [10.0, 10.0, 4.0]).astype(np.float32)


def count(image: np.ndarray, rgb, tolerance: int = 10) -> int:
    return int((np.abs(image.astype(int) - np.asarray(rgb)).max(axis=2) <= tolerance).sum())


def test_cloud_polydata_has_one_vertex_per_point_and_keeps_the_points():
    points = block(1000)
    mesh = cloud_polydata(points, rgb=np.tile(np.uint8(RED), (1000, 1)))
    assert mesh.n_points == 1000 and mesh.n_verts == 1000 and mesh.n_cells == 1000
    assert np.shares_memory(np.asarray(mesh.points), points)  # float32 input: no copy
    assert np.array_equal(mesh.verts.reshape(-1, 2)[:, 1], np.arange(1000))
    assert colour_mode(mesh) == "rgb" and mesh.point_data[RGB_ARRAY].dtype == np.uint8
    values = cloud_polydata(points.astype(np.float64), scalars=points[:, 2])
    assert colour_mode(values) == "scalars" and values.point_data[VALUES_ARRAY].dtype == np.float32
    assert colour_mode(cloud_polydata(points)) == "plain"
    with pytest.raises(ValueError, match="1,000 colours, got 999"):
        cloud_polydata(points, rgb=np.zeros((999, 3), np.uint8))
    with pytest.raises(ValueError, match="values"):
        cloud_polydata(points, scalars=np.zeros(5))


def test_a_mesh_built_on_another_thread_is_drawn(viewport):
    points = block()
    built = {}
    worker = threading.Thread(
        target=lambda: built.setdefault(
            "mesh", cloud_polydata(points, rgb=np.tile(np.uint8(RED), (len(points), 1)))
        )
    )
    worker.start()
    worker.join()
    viewport.show_prepared("w", built["mesh"], reset_camera=True)
    viewport.set_point_size(4)
    assert viewport.has_cloud("w") and viewport.n_points_shown("w") == len(points)
    assert count(viewport.screenshot(), RED) > 300
    viewport.show_prepared("w", cloud_polydata(points[:10]), visible=False)
    assert viewport.n_points_shown("w") == 10 and not viewport.is_visible("w")
    assert count(viewport.screenshot(), RED) == 0


def test_set_scalars_recolours_without_a_new_mesh_or_actor(viewport):
    points = block()
    n = len(points)
    viewport.show_prepared("p", cloud_polydata(points, rgb=np.tile(np.uint8(RED), (n, 1))))
    viewport.reset_camera()
    viewport.set_point_size(4)
    viewport.screenshot()
    entry = viewport._entries["p"]
    actor, mesh = entry["actor"], entry["mesh"]
    vtk_points = mesh.GetPoints().GetData()
    viewport.set_scalars("p", rgb=np.tile(np.uint8(BLUE), (n, 1)))
    image = viewport.screenshot()
    assert count(image, BLUE) > 300 and count(image, RED) == 0
    # The same actor draws the same mesh with the same point array: only colours changed.
    assert viewport._entries["p"]["actor"] is actor and viewport._entries["p"]["mesh"] is mesh
    assert mesh.GetPoints().GetData() is vtk_points
    # From colours to values through a colour map, then a new range and colour map.
    viewport.set_scalars("p", scalars=points[:, 2], cmap="viridis", clim=(0.0, 4.0), title="z")
    mapper = actor.mapper
    assert RGB_ARRAY not in mesh.point_data and mapper.scalar_range == pytest.approx((0.0, 4.0))
    assert mapper.lookup_table.cmap.name == "viridis"
    viewport.set_scalar_bar("p")
    assert viewport.has_scalar_bar()
    colourful = viewport.screenshot()
    assert count(colourful, BLUE) < 50
    viewport.set_scalars("p", clim=(-1.0, 9.0), cmap="cividis")
    assert mapper.scalar_range == pytest.approx((-1.0, 9.0))
    assert mapper.lookup_table.cmap.name == "cividis"
    assert viewport._entries["p"]["actor"] is actor
    # Back to colours, a green the map never draws.
    viewport.set_scalars("p", rgb=np.tile(np.uint8(GREEN), (n, 1)))
    assert count(viewport.screenshot(), GREEN) > 300


def test_set_scalars_refuses_the_wrong_length_and_ignores_unknown_keys(viewport):
    points = block(500)
    viewport.show_prepared("p", cloud_polydata(points, scalars=points[:, 2]))
    with pytest.raises(ValueError, match="500 points, got 499 values"):
        viewport.set_scalars("p", scalars=np.zeros(499))
    with pytest.raises(ValueError, match="colours"):
        viewport.set_scalars("p", rgb=np.zeros((3, 3), np.uint8))
    viewport.set_scalars("missing", rgb=np.zeros((3, 3), np.uint8))  # no error, nothing drawn
    assert not viewport.has_cloud("missing")
    # Without clim, the new values' own range colours them.
    viewport.set_scalars("p", scalars=np.linspace(5.0, 7.0, 500))
    assert viewport._entries["p"]["actor"].mapper.scalar_range == pytest.approx((5.0, 7.0))


def test_show_cloud_keeps_its_behaviour_over_prepared_meshes(viewport):
    points = block()
    viewport.show_cloud("c", points, scalars=points[:, 2], clim=(0.0, 4.0), point_size=3)
    entry = viewport._entries["c"]
    assert entry["mode"] == "scalars" and entry["fixed_size"]
    assert entry["actor"].GetProperty().GetPointSize() == 3.0
    assert entry["actor"].mapper.scalar_range == pytest.approx((0.0, 4.0))
    viewport.show_cloud("c", points)  # plain grey
    image = viewport.screenshot()
    assert count(image, (0xD9, 0xD9, 0xD9)) > 100
    viewport.show_cloud("c", points, rgb=np.tile(np.uint8(RED), (len(points), 1)))
    actor = viewport._entries["c"]["actor"]
    viewport.show_cloud("c", points, rgb=np.tile(np.uint8(BLUE), (len(points), 1)))
    assert viewport._entries["c"]["actor"] is actor  # same points: recoloured in place


# --- layers drawn through prepared meshes (app.layer_drawing) ---------------------------------


@pytest.fixture
def drawing(qtbot, monkeypatch):
    """A session drawn in a viewport, with "big" layers (worker-built meshes) from 1,000 points."""
    import app.layer_drawing as layer_drawing
    from app.state import SessionState

    monkeypatch.setattr(layer_drawing, "PREPARE_ON_WORKER_POINTS", 1_000)
    state = SessionState()
    view = Viewport(off_screen=True)
    qtbot.addWidget(view)
    view.resize(320, 240)
    drawing = layer_drawing.LayerDrawing(state, view)
    yield state, view, drawing
    drawing.close()
    view.close()


def classified_cloud(n: int):
    from processing.cloud import PointCloud

    rng = np.random.default_rng(2)
    points = rng.random((n, 3)) * [10.0, 10.0, 4.0]
    labels = np.where(points[:, 0] < 5.0, 2, 6).astype(np.uint8)
    return PointCloud(
        points,
        fields={"classification": labels, "intensity": rng.random(n).astype(np.float32)},
        name="site",
    )


def test_a_big_layer_is_built_on_a_worker_and_recoloured_in_place(qtbot, drawing):
    state, view, drawing = drawing
    layer = state.add_cloud(classified_cloud(5_000), colour_by="height")
    assert drawing.is_pending(layer.id) and not view.has_cloud(layer.id)  # not built here
    qtbot.waitUntil(lambda: view.has_cloud(layer.id), timeout=10_000)
    assert not drawing.is_pending(layer.id) and view.n_points_shown(layer.id) == 5_000
    entry = view._entries[layer.id]
    actor, mesh = entry["actor"], entry["mesh"]
    assert entry["mode"] == "scalars" and entry["title"] == "Height z (m)"
    # Colour by class: the colours arrive from a worker; the mesh and actor stay.
    with qtbot.waitSignal(drawing.drawn, timeout=10_000):
        state.set_colour_by(layer.id, "classification")
    entry = view._entries[layer.id]
    assert entry["actor"] is actor and entry["mesh"] is mesh and entry["mode"] == "rgb"
    rgb = np.asarray(mesh.point_data["rgb"])
    left = layer.cloud.points[:, 0] < 5.0
    colours = state.class_colours("classification", [2, 6])
    assert (rgb[left] == colours[2]).all() and (rgb[~left] == colours[6]).all()
    # A new class colour recolours in place too.
    with qtbot.waitSignal(drawing.drawn, timeout=10_000):
        state.set_class_colour("classification", 2, (1, 2, 3))
    assert view._entries[layer.id]["actor"] is actor
    assert (np.asarray(mesh.point_data["rgb"])[left] == (1, 2, 3)).all()
    # Hiding a class changes the points drawn: a new mesh, without the hidden class.
    with qtbot.waitSignal(drawing.drawn, timeout=10_000):
        state.set_class_visible("classification", 6, False)
    assert view.n_points_shown(layer.id) == int(left.sum())
    assert view._entries[layer.id]["mesh"] is not mesh


def test_a_superseded_build_is_dropped_and_a_removed_layer_is_never_drawn(qtbot, drawing):
    state, view, drawing = drawing
    layer = state.add_cloud(classified_cloud(3_000), colour_by="height")
    state.set_colour_by(layer.id, "intensity")  # same points: recoloured when the mesh lands
    qtbot.waitUntil(lambda: view.has_cloud(layer.id) and not drawing.is_pending(layer.id))
    qtbot.waitUntil(lambda: view._entries[layer.id]["title"] == "Intensity", timeout=10_000)
    values = np.asarray(view._entries[layer.id]["mesh"].point_data["values"])
    assert np.allclose(values, layer.cloud.fields["intensity"])
    other = state.add_cloud(classified_cloud(2_000))
    state.remove_layer(other.id)
    qtbot.wait(300)
    from PySide6.QtCore import QThreadPool

    QThreadPool.globalInstance().waitForDone(10_000)
    qtbot.wait(100)
    assert not view.has_cloud(other.id) and not drawing.is_pending(other.id)


def test_small_layers_are_still_drawn_at_once(qtbot, drawing):
    state, view, drawing = drawing
    layer = state.add_cloud(classified_cloud(500), colour_by="intensity")
    assert view.has_cloud(layer.id) and not drawing.is_pending(layer.id)
    actor = view._entries[layer.id]["actor"]
    state.set_colour_by(layer.id, "height")
    assert view._entries[layer.id]["actor"] is actor  # same points: recoloured in place
    assert view._entries[layer.id]["title"] == "Height z (m)"
