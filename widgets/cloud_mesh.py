"""Point-cloud meshes for the viewport, built on any thread.

Turning a few million points into a ``pyvista.PolyData`` (the points as a VTK
array, one vertex cell per point, the colour array) takes a quarter of a second
for 10M points; done on the GUI thread it freezes the window. :func:`cloud_polydata`
does it on the caller's thread (a worker), so the GUI thread only hands the finished
mesh to :meth:`widgets.viewport.Viewport.show_prepared`. No OpenGL is touched here:
VTK data objects may be made on one thread and drawn on another.
"""

from __future__ import annotations

import numpy as np

#: Point array names the viewport colours by: ``RGB_ARRAY`` (N, 3) uint8 drawn as is,
#: ``VALUES_ARRAY`` (N,) float32 mapped through a colour map.
RGB_ARRAY = "rgb"
VALUES_ARRAY = "values"
#: Vertex cells are stored as 32-bit ids below this many points: half the memory of
#: VTK's 64-bit ids (40 instead of 80 MB for 10M points) and half the time to fill.
_INT32_LIMIT = np.iinfo(np.int32).max


def vertex_cells(n_points: int):
    """One vertex cell per point (``pyvista.CellArray``), ids 0..n-1 in fixed-size storage."""
    from pyvista import CellArray

    dtype = np.int32 if n_points < _INT32_LIMIT else np.int64
    return CellArray.from_regular_cells(np.arange(n_points, dtype=dtype).reshape(-1, 1))


def cloud_polydata(
    points: np.ndarray,
    *,
    rgb: np.ndarray | None = None,
    scalars: np.ndarray | None = None,
):
    """A ``pyvista.PolyData`` of ``points`` with vertex cells, ready to draw.

    Parameters
    ----------
    points
        (N, 3) coordinates in the viewport's local frame; kept without a copy when
        already C-contiguous float32.
    rgb
        (N, 3) colours (any integer or float 0..255 array; stored as uint8) under the
        point array :data:`RGB_ARRAY`.
    scalars
        (N,) values (stored as float32) under :data:`VALUES_ARRAY`; ignored when
        ``rgb`` is given. With neither the cloud is drawn in one plain colour.

    Returns
    -------
    pyvista.PolyData
        Safe to build on a worker thread and to show later on the GUI thread.
    """
    import pyvista

    points = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(points)
    mesh = pyvista.PolyData(points, verts=vertex_cells(n))
    # VTK caches bounds until the points or cells change: computed here, the first
    # render (camera reset, clipping range) finds them instead of scanning the
    # cells on the GUI thread (0.3 s for 10M points).
    mesh.GetBounds()
    mesh.GetCellsBounds([0.0] * 6)
    if n == 0:
        return mesh  # VTK takes no empty point arrays; nothing is drawn anyway
    if rgb is not None:
        colours = np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 3)
        if len(colours) != n:
            raise ValueError(f"A cloud of {n:,} points needs {n:,} colours, got {len(colours):,}.")
        mesh.point_data[RGB_ARRAY] = colours
    elif scalars is not None:
        values = np.ascontiguousarray(scalars, dtype=np.float32).reshape(-1)
        if len(values) != n:
            raise ValueError(f"A cloud of {n:,} points needs {n:,} values, got {len(values):,}.")
        mesh.point_data[VALUES_ARRAY] = values
    return mesh


def colour_mode(mesh) -> str:
    """How ``mesh`` is coloured: ``"rgb"``, ``"scalars"`` or ``"plain"`` (by its point arrays)."""
    names = mesh.point_data.keys()
    if RGB_ARRAY in names:
        return "rgb"
    if VALUES_ARRAY in names:
        return "scalars"
    return "plain"
