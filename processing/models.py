"""Design models: the as-designed geometry a scan is compared against.

A :class:`DesignModel` is a triangle soup in the same *local frame plus global
shift* convention as :class:`processing.cloud.PointCloud` (global = local +
shift), so survey-scale models (UTM, state planes) keep millimetre precision
after the shift is taken off. Triangles may belong to *elements* (one per IFC
product: a wall, a slab, a column), which is what lets a distance map say
*which* designed object a point is nearest to.

Readers
-------
``.ply .stl .off .gltf .glb``
    Open3D's ``read_triangle_mesh``. A PLY with vertices but no faces is a
    point cloud, not a model: load it as a scan layer (a cloud can be the
    reference of a distance map directly). Open3D parses OFF and glTF
    coordinates as float32; PLY keeps float64 (see the warning on
    :func:`load_design_model`).
``.obj``
    Our own reader, because Open3D's (tinyobjloader) parses vertices as
    float32, which rounds UTM northings by up to 0.25 m. Polygons are
    fan-triangulated; each named ``o``/``g`` group becomes an element (IFC
    exporters such as IfcConvert write one group per product).
``.ifc``
    ifcopenshell's geometry iterator in world coordinates (metres, IFC length
    units converted by ifcopenshell); one :class:`ModelElement` per product
    with geometry, carrying its IFC type, ``Name`` and ``GlobalId``.

Examples
--------
>>> import numpy as np
>>> model = DesignModel.from_global(
...     np.array([[500000.0, 4100000.0, 0.0], [500001.0, 4100000.0, 0.0], [500000.0, 4100001.0, 0.0]]),
...     np.array([[0, 1, 2]]),
... )
>>> model.shift.tolist(), model.vertices[1].tolist()
([500000.0, 4100000.0, 0.0], [1.0, 0.0, 0.0])
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from processing.cloud import choose_shift
from processing.errors import InvalidCloudError, OperationCancelled, ScanReadError
from processing.progress import CancelFlag, ProgressCallback, check_cancel, report

#: Mesh formats read through Open3D (``open3d.io.read_triangle_mesh``).
MESH_EXTENSIONS = (".ply", ".stl", ".obj", ".off", ".gltf", ".glb")
#: Building-information models read through ifcopenshell.
IFC_EXTENSIONS = (".ifc",)
#: Every extension :func:`load_design_model` accepts.
MODEL_EXTENSIONS = MESH_EXTENSIONS + IFC_EXTENSIONS


def _readonly(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


@dataclass(frozen=True)
class ModelElement:
    """One designed object (an IFC product) that owns some of a model's triangles.

    Parameters
    ----------
    index
        Position in :attr:`DesignModel.elements` (what ``triangle_element`` holds).
    name
        The element's ``Name`` (may be empty).
    ifc_type
        IFC class, e.g. ``"IfcWall"``; empty for non-IFC sources.
    guid
        The IFC ``GlobalId``; empty for non-IFC sources.
    """

    index: int
    name: str
    ifc_type: str
    guid: str

    @property
    def label(self) -> str:
        """``"IfcWall 'Wall-012'"``, or just the type or name when one is empty."""
        if self.ifc_type and self.name:
            return f"{self.ifc_type} '{self.name}'"
        return self.ifc_type or (f"'{self.name}'" if self.name else f"element {self.index}")


@dataclass(frozen=True, eq=False)
class DesignModel:
    """A triangle mesh in a local frame, optionally split into named elements.

    Parameters
    ----------
    vertices
        (V, 3) float64 local coordinates; global = ``vertices + shift``.
    triangles
        (T, 3) int32 vertex indices.
    shift
        (3,) float64 global shift (same convention as ``PointCloud.shift``).
    triangle_element
        (T,) int32 index into ``elements`` per triangle, -1 for none.
    elements
        The model's elements, ``elements[i].index == i``.
    name
        Shown to the user (the file stem for loaded models).
    source
        File the model was read from, if any.

    Raises
    ------
    InvalidCloudError
        Wrong shapes, non-finite vertices, vertex indices or element indices
        out of range.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    shift: np.ndarray
    triangle_element: np.ndarray
    elements: tuple[ModelElement, ...] = ()
    name: str = ""
    source: Path | None = None

    def __post_init__(self) -> None:
        vertices = np.asarray(self.vertices, dtype=np.float64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise InvalidCloudError(
                f"Design model '{self.name}': vertices must be (V, 3), got {vertices.shape}."
            )
        if not np.isfinite(vertices).all():
            raise InvalidCloudError(f"Design model '{self.name}' has NaN or infinite vertices.")
        triangles = np.asarray(self.triangles)
        if triangles.size == 0:
            triangles = triangles.reshape(0, 3)
        if triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.dtype.kind not in "iu":
            raise InvalidCloudError(
                f"Design model '{self.name}': triangles must be (T, 3) integers, "
                f"got {triangles.shape} {triangles.dtype}."
            )
        if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(vertices)):
            raise InvalidCloudError(
                f"Design model '{self.name}': triangle vertex indices must lie in "
                f"0..{len(vertices) - 1}."
            )
        triangles = triangles.astype(np.int32)
        element_of = np.asarray(self.triangle_element)
        if element_of.size == 0:
            element_of = element_of.astype(np.int32)
        if element_of.shape != (len(triangles),) or element_of.dtype.kind not in "iu":
            raise InvalidCloudError(
                f"Design model '{self.name}': triangle_element must be ({len(triangles)},) "
                f"integers, got {element_of.shape} {element_of.dtype}."
            )
        elements = tuple(self.elements)
        if len(element_of) and (element_of.min() < -1 or element_of.max() >= len(elements)):
            raise InvalidCloudError(
                f"Design model '{self.name}': triangle_element must lie in -1..{len(elements) - 1}."
            )
        for position, element in enumerate(elements):
            if element.index != position:
                raise InvalidCloudError(
                    f"Design model '{self.name}': element {element.label} has index "
                    f"{element.index} but sits at position {position}."
                )
        shift = np.asarray(self.shift, dtype=np.float64).reshape(3)
        object.__setattr__(self, "vertices", _readonly(vertices))
        object.__setattr__(self, "triangles", _readonly(triangles))
        object.__setattr__(self, "shift", _readonly(shift.copy()))
        object.__setattr__(self, "triangle_element", _readonly(element_of.astype(np.int32)))
        object.__setattr__(self, "elements", elements)
        if self.source is not None:
            object.__setattr__(self, "source", Path(self.source))

    @classmethod
    def from_global(
        cls,
        global_vertices: np.ndarray,
        triangles: np.ndarray,
        triangle_element: np.ndarray | None = None,
        elements: Sequence[ModelElement] = (),
        *,
        shift: np.ndarray | None = None,
        current_shift: np.ndarray | None = None,
        name: str = "",
        source: Path | str | None = None,
    ) -> DesignModel:
        """Build a model from global coordinates, choosing the shift if not given.

        ``current_shift`` (the session's shift) is reused when the model fits
        it, like ``PointCloud.from_global``; ``triangle_element`` defaults to
        -1 (no elements) for every triangle.
        """
        xyz = np.asarray(global_vertices, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InvalidCloudError(f"Vertices must be a (V, 3) array, got shape {xyz.shape}.")
        if shift is None:
            if len(xyz) and np.isfinite(xyz).all():
                shift = choose_shift(xyz.min(axis=0), xyz.max(axis=0), current_shift)
            else:
                shift = np.zeros(3)
        shift = np.asarray(shift, dtype=np.float64)
        triangles = np.asarray(triangles)
        if triangle_element is None:
            triangle_element = np.full(len(triangles), -1, dtype=np.int32)
        return cls(
            vertices=xyz - shift,
            triangles=triangles,
            shift=shift,
            triangle_element=np.asarray(triangle_element),
            elements=tuple(elements),
            name=name,
            source=Path(source) if source is not None else None,
        )

    # queries ------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @property
    def global_vertices(self) -> np.ndarray:
        """(V, 3) float64 global coordinates (a new array)."""
        return self.vertices + self.shift

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Local (min, max) corners; raises on a model without vertices."""
        if not len(self.vertices):
            raise InvalidCloudError(f"Design model '{self.name}' has no vertices.")
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def with_shift(self, shift: np.ndarray) -> DesignModel:
        """The same global geometry expressed relative to another shift."""
        shift = np.asarray(shift, dtype=np.float64).reshape(3)
        if np.array_equal(shift, self.shift):
            return self
        return DesignModel(
            vertices=self.vertices + (self.shift - shift),
            triangles=self.triangles,
            shift=shift,
            triangle_element=self.triangle_element,
            elements=self.elements,
            name=self.name,
            source=self.source,
        )

    def element_name(self, index: int) -> str:
        """``"IfcWall 'Wall-012'"`` for element ``index``, ``""`` for -1 (no element)."""
        if index < 0 or index >= len(self.elements):
            return ""
        return self.elements[index].label


# reading ------------------------------------------------------------------------------
def load_design_model(
    path: str | Path,
    *,
    current_shift: np.ndarray | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> DesignModel:
    """Read a design model: a triangle mesh file or an IFC building model.

    Parameters
    ----------
    path
        ``.ply .stl .obj .off .gltf .glb`` (Open3D) or ``.ifc`` (ifcopenshell).
    current_shift
        (3,) global shift of the session's layers; reused when the model fits
        within :data:`processing.cloud.SHIFT_LIMIT` of it, so scan and model
        share one local frame.
    progress, cancel
        Optional progress callback (fraction, message) and cancel flag
        (checked between IFC products).

    Returns
    -------
    DesignModel
        Named after the file stem, ``source`` set. IFC models have one
        element per product with geometry; mesh files have no elements.

    Raises
    ------
    ScanReadError
        Missing, empty, corrupt or unsupported file; a mesh with no
        triangles (a PLY point cloud is pointed to the scan reader); an IFC
        file without any product geometry.
    OperationCancelled
        When ``cancel`` returned true.

    Warnings
    --------
    Open3D parses OFF and glTF vertices as float32, which at UTM northings
    (~4e6 m) rounds to about 0.25 m. Export survey-coordinate models as PLY
    (float64), OBJ (read here in float64) or IFC.
    """
    path = Path(path)
    if not path.exists():
        raise ScanReadError(path, "the file does not exist.")
    if not path.is_file():
        raise ScanReadError(path, "this is not a file.")
    if path.stat().st_size == 0:
        raise ScanReadError(path, "the file is empty (0 bytes).")
    suffix = path.suffix.lower()
    if suffix not in MODEL_EXTENSIONS:
        raise ScanReadError(
            path,
            f"'{path.suffix or '(no extension)'}' is not a design-model format; "
            f"use one of {', '.join(MODEL_EXTENSIONS)}.",
        )
    check_cancel(cancel)
    report(progress, 0.0, f"Reading {path.name}")
    try:
        if suffix in IFC_EXTENSIONS:
            vertices, triangles, element_of, elements = _read_ifc(path, progress, cancel)
        elif suffix == ".obj":
            vertices, triangles, element_of, elements = _read_obj(path, cancel)
        else:
            vertices, triangles = _read_mesh(path)
            element_of, elements = np.full(len(triangles), -1, dtype=np.int32), ()
        model = DesignModel.from_global(
            vertices,
            triangles,
            element_of,
            elements,
            current_shift=current_shift,
            name=path.stem,
            source=path,
        )
    except (ScanReadError, OperationCancelled):
        raise
    except InvalidCloudError as exc:
        raise ScanReadError(path, str(exc)) from exc
    except MemoryError:
        raise ScanReadError(path, "not enough memory to load this model.") from None
    except Exception as exc:  # noqa: BLE001 - reader library errors become ours
        raise ScanReadError(path, f"{type(exc).__name__}: {exc}") from exc
    report(progress, 1.0, f"Read {model.n_triangles:,} triangles from {path.name}")
    return model


def _read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    # Open3D reports unreadable files as warnings and an empty mesh; we say it ourselves.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(
            str(path), enable_post_processing=False, print_progress=False
        )
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64)
    kind = path.suffix.lower().lstrip(".").upper()
    if not len(vertices):
        raise ScanReadError(
            path, f"no mesh could be read from it (corrupt, truncated or not a {kind} file)."
        )
    if not len(triangles):
        hint = (
            " It is a point cloud: load it as a scan layer, or use that layer as the reference."
            if kind == "PLY"
            else ""
        )
        raise ScanReadError(path, f"it has {len(vertices):,} vertices but no triangles.{hint}")
    if not np.isfinite(vertices).all():
        raise ScanReadError(path, "some vertices have NaN or infinite coordinates.")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise ScanReadError(path, "some triangles refer to vertices that do not exist.")
    return vertices, triangles


def _read_obj(
    path: Path, cancel: CancelFlag | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[ModelElement, ...]]:
    """Vertices (float64), fan-triangulated faces and ``o``/``g`` groups of an OBJ file."""
    vertices: list[tuple[float, float, float]] = []
    triangles: list[tuple[int, int, int]] = []
    triangle_group: list[int] = []
    groups: dict[str, int] = {}
    group = -1
    with open(path, encoding="utf-8", errors="replace") as handle:
        for number, line in enumerate(handle, start=1):
            if number % 200_000 == 0:
                check_cancel(cancel)
            words = line.split()
            if not words:
                continue
            tag = words[0]
            try:
                if tag == "v":
                    vertices.append((float(words[1]), float(words[2]), float(words[3])))
                elif tag == "f":
                    corners = []
                    for word in words[1:]:
                        index = int(word.split("/", 1)[0])
                        # OBJ indices are 1-based; negative ones count back from the last vertex.
                        corners.append(index - 1 if index > 0 else len(vertices) + index)
                    if len(corners) < 3:
                        raise ValueError("a face needs at least 3 vertices")
                    for k in range(1, len(corners) - 1):
                        triangles.append((corners[0], corners[k], corners[k + 1]))
                        triangle_group.append(group)
                elif tag in ("o", "g"):
                    name = " ".join(words[1:])
                    group = groups.setdefault(name, len(groups)) if name else -1
            except (ValueError, IndexError) as exc:
                raise ScanReadError(path, f"line {number} is not valid OBJ ({exc}).") from None
    if not vertices:
        raise ScanReadError(path, "no mesh could be read from it (no 'v' vertex lines).")
    if not triangles:
        raise ScanReadError(path, f"it has {len(vertices):,} vertices but no faces.")
    triangle_array = np.asarray(triangles, dtype=np.int64)
    if triangle_array.min() < 0 or triangle_array.max() >= len(vertices):
        raise ScanReadError(path, "some faces refer to vertices that do not exist.")
    vertex_array = np.asarray(vertices, dtype=np.float64)
    if not np.isfinite(vertex_array).all():
        raise ScanReadError(path, "some vertices have NaN or infinite coordinates.")
    # Only groups that own faces become elements (exporters also write empty groups).
    group_array = np.asarray(triangle_group, dtype=np.int64)
    used = np.unique(group_array[group_array >= 0])
    # One spare slot at the end: faces outside any group (-1) index it and stay -1.
    renumber = np.full(len(groups) + 1, -1, dtype=np.int32)
    renumber[used] = np.arange(len(used), dtype=np.int32)
    names = {index: name for name, index in groups.items()}
    elements = tuple(
        ModelElement(index=i, name=names[int(g)], ifc_type="", guid="") for i, g in enumerate(used)
    )
    return vertex_array, triangle_array, renumber[group_array], elements


def _read_ifc(
    path: Path, progress: ProgressCallback | None, cancel: CancelFlag | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[ModelElement, ...]]:
    try:
        import ifcopenshell
        import ifcopenshell.geom
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise ScanReadError(path, "reading IFC needs the 'ifcopenshell' package.") from exc

    try:
        ifc = ifcopenshell.open(str(path))
    except Exception as exc:  # noqa: BLE001 - ifcopenshell raises assorted parse errors
        raise ScanReadError(path, f"this is not a readable IFC file ({exc}).") from exc
    settings = ifcopenshell.geom.settings()
    # World coordinates: every product's placement chain applied, so triangles of all
    # products share one frame (and UTM-placed sites stay at their survey coordinates).
    settings.set("use-world-coords", True)
    iterator = ifcopenshell.geom.iterator(settings, ifc, max(1, min(4, os.cpu_count() or 1)))
    if not iterator.initialize():
        raise ScanReadError(path, "the IFC file has no product with 3-D geometry.")
    vertex_blocks: list[np.ndarray] = []
    triangle_blocks: list[np.ndarray] = []
    element_blocks: list[np.ndarray] = []
    elements: list[ModelElement] = []
    n_vertices = 0
    while True:
        check_cancel(cancel)
        shape = iterator.get()
        geometry = shape.geometry
        verts = np.asarray(geometry.verts, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(geometry.faces, dtype=np.int64).reshape(-1, 3)
        if len(faces):
            index = len(elements)
            elements.append(
                ModelElement(
                    index=index,
                    name=str(shape.name or ""),
                    ifc_type=str(shape.type),
                    guid=str(shape.guid),
                )
            )
            vertex_blocks.append(verts)
            triangle_blocks.append(faces + n_vertices)
            element_blocks.append(np.full(len(faces), index, dtype=np.int32))
            n_vertices += len(verts)
        report(progress, 0.95 * iterator.progress() / 100.0, f"Triangulating {path.name}")
        if not iterator.next():
            break
    if not elements:
        raise ScanReadError(path, "the IFC file has no product with 3-D geometry.")
    return (
        np.concatenate(vertex_blocks),
        np.concatenate(triangle_blocks),
        np.concatenate(element_blocks),
        tuple(elements),
    )


def write_obj(model: DesignModel, path: str | Path) -> Path:
    """Write ``model`` as a Wavefront OBJ in global coordinates, one ``o`` group per element.

    Coordinates are written with 4 decimals (0.1 mm), enough at survey scale; the
    file reads back with :func:`load_design_model`, elements named by their labels.
    Atomic: an existing file at ``path`` is replaced only when the write succeeded.
    """
    from processing.atomic import atomic_output

    target = Path(path)
    order = np.argsort(model.triangle_element, kind="stable")
    groups = model.triangle_element[order]
    with atomic_output(target) as tmp, open(tmp, "w", encoding="utf-8") as handle:
        handle.write(f"# {model.name or target.stem}: written by BuildScan\n")
        np.savetxt(handle, model.global_vertices, fmt="v %.4f %.4f %.4f")
        starts = np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]])
        for begin, end in zip(starts, np.r_[starts[1:], len(groups)], strict=True):
            element = int(groups[begin])
            if element >= 0:
                item = model.elements[element]
                handle.write(f"o {item.name or item.ifc_type or f'element_{element}'}\n")
            np.savetxt(handle, model.triangles[order[begin:end]] + 1, fmt="f %d %d %d")
    return target
