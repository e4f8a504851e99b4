"""Seed inputs of the fuzz campaign, built on demand in one folder with BuildScan's own
commands and functions (``main.py generate``, ``make-facade``, ``import``,
``write_scan``, ``save_project``, ``save_checkpoint``).

PCD, ASCII PLY and NPY have no BuildScan writer, so small writers here produce
them from a cloud BuildScan generated; the E57 seed is written with pye57 (the
library BuildScan reads E57 with), as BuildScan does not write E57. Every seed
is built once per campaign and copied into each case's own folder, so no case
can damage another's input.
"""

from __future__ import annotations

import shutil
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

from benchmarks.fuzz.mutations import lzf_literal

REPO = Path(__file__).resolve().parents[2]
MAIN = REPO / "main.py"

#: Scan seeds by name: what the readers area mutates.
SCAN_SEEDS = (
    "scan_ascii.ply",
    "scan_binary.ply",
    "scan_ascii.pcd",
    "scan_binary.pcd",
    "scan_compressed.pcd",
    "scan.las",
    "scan.laz",
    "scan14.las",
    "scan14.laz",
    "scan.xyz",
    "scan.csv",
    "scan.npy",
    "scan.npz",
    "scan.e57",
)
SCAN_POINTS = 2000


class SeedError(RuntimeError):
    """A seed could not be built (the campaign cannot run that area)."""


def run_cli(args: list[str], cwd: Path, timeout: float = 300) -> None:
    """``python main.py ARGS`` that must succeed (seeds come from working commands)."""
    completed = subprocess.run(
        [sys.executable, str(MAIN), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if completed.returncode != 0:
        raise SeedError(f"main.py {' '.join(args)} failed: {completed.stderr.strip()}")


def copy_seed(source: Path, target: Path) -> Path:
    """A real copy (never a link) of a seed file or folder."""
    if source.is_dir():
        shutil.copytree(source, target, symlinks=True)
    else:
        shutil.copyfile(source, target)
    return target


# --- writers for formats BuildScan reads but does not write ------------------------------------


def _packed_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.uint32)
    return ((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]).view(np.float32)


def write_pcd(path: Path, points: np.ndarray, intensity: np.ndarray, rgb: np.ndarray, kind: str):
    """PCD v0.7 with fields x y z intensity rgb (packed float), in ``kind`` encoding."""
    n = len(points)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity rgb\n"
        "SIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {kind}\n"
    ).encode("ascii")
    columns = [points[:, 0], points[:, 1], points[:, 2], intensity]
    columns = [c.astype("<f4") for c in columns] + [_packed_rgb(rgb).astype("<f4")]
    if kind == "ascii":
        packed = _packed_rgb(rgb)
        lines = [
            f"{p[0]:.4f} {p[1]:.4f} {p[2]:.4f} {i:.3f} {c!r}"
            for p, i, c in zip(points, intensity, packed.tolist(), strict=True)
        ]
        body = ("\n".join(lines) + "\n").encode("ascii")
    elif kind == "binary":
        table = np.empty(n, dtype=[(k, "<f4") for k in ("x", "y", "z", "intensity", "rgb")])
        for key, column in zip(table.dtype.names, columns, strict=True):
            table[key] = column
        body = table.tobytes()
    else:  # binary_compressed: field-major, LZF, preceded by the two size words
        raw = b"".join(c.tobytes() for c in columns)
        compressed = lzf_literal(raw)
        body = struct.pack("<II", len(compressed), len(raw)) + compressed
    path.write_bytes(header + body)


def write_ascii_ply(path: Path, points: np.ndarray, rgb: np.ndarray) -> None:
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(points)}",
        "property double x",
        "property double y",
        "property double z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "end_header",
    ]
    lines += [
        f"{p[0]:.5f} {p[1]:.5f} {p[2]:.5f} {c[0]} {c[1]} {c[2]}"
        for p, c in zip(points, rgb.astype(int), strict=True)
    ]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces = [], []
    for line in path.read_text(encoding="utf-8").splitlines():
        words = line.split()
        if words[:1] == ["v"]:
            vertices.append([float(w) for w in words[1:4]])
        elif words[:1] == ["f"]:
            faces.append([int(w.split("/")[0]) - 1 for w in words[1:]])
    return np.array(vertices), faces


def write_ply_mesh(path: Path, vertices: np.ndarray, faces: list[list[int]]) -> None:
    """An ASCII PLY mesh (vertex + face elements)."""
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(vertices)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(faces)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    lines += [f"{v[0]:.4f} {v[1]:.4f} {v[2]:.4f}" for v in vertices]
    lines += [f"{len(f)} " + " ".join(str(i) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")


def write_ifc(path: Path) -> None:
    """A small IFC4 design: a 40 x 30 m slab and two walls standing on the generated site."""
    import ifcopenshell
    import ifcopenshell.api.aggregate
    import ifcopenshell.api.context
    import ifcopenshell.api.geometry
    import ifcopenshell.api.root
    import ifcopenshell.api.spatial
    import ifcopenshell.api.unit

    model = ifcopenshell.file(schema="IFC4")
    project = ifcopenshell.api.root.create_entity(model, ifc_class="IfcProject", name="Fuzz")
    ifcopenshell.api.unit.assign_unit(model)
    context = ifcopenshell.api.context.add_context(model, context_type="Model")
    body = ifcopenshell.api.context.add_context(
        model,
        context_type="Model",
        context_identifier="Body",
        target_view="MODEL_VIEW",
        parent=context,
    )
    site = ifcopenshell.api.root.create_entity(model, ifc_class="IfcSite", name="Site")
    ifcopenshell.api.aggregate.assign_object(model, relating_object=project, products=[site])
    products = []
    for index, (x, y) in enumerate(((9.5, 14.5), (19.5, 14.5))):
        wall = ifcopenshell.api.root.create_entity(model, ifc_class="IfcWall", name=f"Pier-{index}")
        placement = np.eye(4)
        placement[:3, 3] = (x, y, 0.0)
        ifcopenshell.api.geometry.edit_object_placement(model, product=wall, matrix=placement)
        shape = ifcopenshell.api.geometry.add_wall_representation(
            model, context=body, length=1.0, height=6.0, thickness=1.0
        )
        ifcopenshell.api.geometry.assign_representation(model, product=wall, representation=shape)
        products.append(wall)
    slab = ifcopenshell.api.root.create_entity(model, ifc_class="IfcSlab", name="Ground")
    placement = np.eye(4)
    ifcopenshell.api.geometry.edit_object_placement(model, product=slab, matrix=placement)
    shape = ifcopenshell.api.geometry.add_slab_representation(
        model, context=body, depth=0.3, polyline=[(0, 0), (40, 0), (40, 30), (0, 30)]
    )
    ifcopenshell.api.geometry.assign_representation(model, product=slab, representation=shape)
    products.append(slab)
    ifcopenshell.api.spatial.assign_container(model, relating_structure=site, products=products)
    model.write(str(path))


def write_e57(path: Path, points: np.ndarray, intensity: np.ndarray) -> None:
    import pye57

    data = {
        "cartesianX": points[:, 0].astype(np.float64),
        "cartesianY": points[:, 1].astype(np.float64),
        "cartesianZ": points[:, 2].astype(np.float64),
        "intensity": intensity.astype(np.float64),
        "cartesianInvalidState": np.zeros(len(points), dtype=np.int8),
    }
    with pye57.E57(str(path), mode="w") as e57:
        e57.write_scan_raw(data, name="fuzz", rotation=np.array([1.0, 0, 0, 0]),
                           translation=np.array([0.0, 0.0, 0.0]))  # fmt: skip


def write_npy_bomb(path: Path, n_points: int) -> None:
    """An NPZ whose ``points`` member inflates from a few MB to ``n_points`` x 3 doubles
    of zeros (streamed, so building it never holds the array)."""
    from numpy.lib import format as npy_format

    header = {"descr": "<f8", "fortran_order": False, "shape": (n_points, 3)}
    chunk = bytes(8 * 3 * 1_000_000)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as archive:
        with archive.open("points.npy", "w", force_zip64=True) as member:
            npy_format.write_array_header_2_0(member, header)
            left = n_points * 24
            while left > 0:
                part = chunk[: min(len(chunk), left)]
                member.write(part)
                left -= len(part)
        archive.writestr("shift.npy", _npy_bytes(np.zeros(3)))


def _npy_bytes(array: np.ndarray) -> bytes:
    import io

    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


# --- the seed folder ----------------------------------------------------------------------------


class Seeds:
    """Lazily built seed files in ``folder``; each property builds its seeds once."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._built: dict[str, object] = {}
        self.skipped: dict[str, str] = {}
        self.scan_arrays: tuple[np.ndarray, np.ndarray] | None = None

    def _once(self, key: str, build):
        if key not in self._built:
            self._built[key] = build()
        return self._built[key]

    # scans in every format -------------------------------------------------------------------
    def scans(self) -> dict[str, Path]:
        """Name -> path of a small scan in every readable format (see :data:`SCAN_SEEDS`)."""
        return self._once("scans", self._build_scans)

    def _build_scans(self) -> dict[str, Path]:
        from processing.io import read_scan, write_scan

        folder = self.folder
        base = folder / "base.las"
        run_cli(
            ["generate", "--kind", "temple", "--points", str(SCAN_POINTS), "--seed", "3",
             "--out", base.name],
            folder,
        )  # fmt: skip
        cloud = read_scan(base)
        points = cloud.global_points
        rgb = cloud.fields["rgb"] if "rgb" in cloud.fields else np.zeros((len(points), 3))
        intensity = np.asarray(
            cloud.fields.get("intensity", np.zeros(len(points))), dtype=np.float64
        )
        self.scan_arrays = (points, intensity)
        out: dict[str, Path] = {}
        for name in ("scan_binary.ply", "scan.las", "scan.laz", "scan.xyz", "scan.csv",
                     "scan.npz"):  # fmt: skip
            out[name] = write_scan(cloud, folder / name)
        # Class codes above 31 make write_scan choose LAS 1.4 (point format 6 or 7), whose
        # header has the 64-bit point count and the EVLR fields.
        from processing.cloud import PointCloud

        codes = np.where(np.arange(len(points)) % 2 == 0, 65, 2).astype(np.uint8)
        labelled = PointCloud(
            points=cloud.points,
            shift=cloud.shift,
            fields={**cloud.fields, "building_class": codes},
            name="labelled",
        )
        for name in ("scan14.las", "scan14.laz"):
            out[name] = write_scan(labelled, folder / name, label_field="building_class")
        write_ascii_ply(folder / "scan_ascii.ply", points, rgb)
        out["scan_ascii.ply"] = folder / "scan_ascii.ply"
        for kind, name in (("ascii", "scan_ascii.pcd"), ("binary", "scan_binary.pcd"),
                           ("binary_compressed", "scan_compressed.pcd")):  # fmt: skip
            write_pcd(folder / name, points, intensity, rgb, kind)
            out[name] = folder / name
        np.save(folder / "scan.npy", points, allow_pickle=False)
        out["scan.npy"] = folder / "scan.npy"
        try:
            write_e57(folder / "scan.e57", points, intensity)
            out["scan.e57"] = folder / "scan.e57"
        except Exception as error:  # noqa: BLE001 - reported as a skip, not a crash
            self.skipped["scan.e57"] = f"pye57 could not write an E57 seed ({error})"
        return {name: out[name] for name in SCAN_SEEDS if name in out}

    def npz_bomb(self, n_points: int = 60_000_000) -> Path:
        """A few-MB NPZ that inflates to ``n_points`` points (1.4 GB by default)."""

        def build() -> Path:
            path = self.folder / "bomb.npz"
            write_npy_bomb(path, n_points)
            return path

        return self._once("npz_bomb", build)

    # a site with its design models -----------------------------------------------------------
    def site(self) -> dict[str, Path]:
        """``scan`` (site.laz), ``obj`` (its design), ``ply`` (the design as a PLY mesh),
        ``ifc`` (a small IFC design of the same site)."""
        return self._once("site", self._build_site)

    def _build_site(self) -> dict[str, Path]:
        folder = self.folder
        run_cli(["generate", "--kind", "site", "--points", "4000", "--seed", "1",
                 "--out", "site.laz"], folder)  # fmt: skip
        obj = folder / "site_design.obj"
        vertices, faces = read_obj(obj)
        write_ply_mesh(folder / "site_design.ply", vertices, faces)
        paths = {"scan": folder / "site.laz", "obj": obj, "ply": folder / "site_design.ply"}
        try:
            write_ifc(folder / "site_design.ifc")
            paths["ifc"] = folder / "site_design.ifc"
        except Exception as error:  # noqa: BLE001 - reported as a skip
            self.skipped["site_design.ifc"] = f"ifcopenshell could not write the IFC ({error})"
        return paths

    def moved_site(self) -> Path:
        """The site scan turned 3 degrees and shifted 0.4 m: a registration source."""

        def build() -> Path:
            from processing.cloud import PointCloud
            from processing.io import read_scan, write_scan

            cloud = read_scan(self.site()["scan"])
            angle = np.radians(3.0)
            turn = np.array(
                [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
            )
            moved = cloud.global_points @ turn.T + np.array([0.4, -0.2, 0.1])
            return write_scan(PointCloud(moved, name="moved"), self.folder / "site_moved.laz")

        return self._once("moved", build)

    def converted(self, source: Path, suffix: str) -> Path:
        """``source`` rewritten by ``write_scan`` in the format of ``suffix`` (e.g. a CSV scan
        for an output option that only writes CSV)."""

        def build() -> Path:
            from processing.io import read_scan, write_scan

            return write_scan(read_scan(source), self.folder / f"{source.stem}{suffix}")

        return self._once(f"converted:{source.name}:{suffix}", build)

    def matrix(self) -> Path:
        def build() -> Path:
            path = self.folder / "init.txt"
            path.write_text("1 0 0 0.1\n0 1 0 -0.1\n0 0 1 0\n0 0 0 1\n", encoding="ascii")
            return path

        return self._once("matrix", build)

    def facade(self) -> Path:
        def build() -> Path:
            run_cli(["make-facade", "--points", "20000", "--seed", "2", "--out", "facade.laz"],
                    self.folder)  # fmt: skip
            return self.folder / "facade.laz"

        return self._once("facade", build)

    def big_scan(self) -> Path:
        """A 600,000-point LAS (about 20 MB): long enough to write that a signal lands mid-write."""

        def build() -> Path:
            run_cli(["generate", "--kind", "hall", "--points", "600000", "--seed", "4",
                     "--out", "big.las"], self.folder)  # fmt: skip
            return self.folder / "big.las"

        return self._once("big", build)

    def store(self) -> Path:
        """A tile store of the site scan (2 x 2 tiles of 20 m), made by ``main.py import``."""

        def build() -> Path:
            self.site()
            run_cli(["import", "site.laz", "--store", "site.tiles", "--tile", "20"], self.folder)
            return self.folder / "site.tiles"

        return self._once("store", build)

    def checkpoint(self) -> Path:
        """A tiny untrained RandLA-Net (2 classes, xyz + height) saved with its card."""

        def build() -> Path:
            import torch

            from processing.semantic.checkpoint import ModelCard, save_checkpoint
            from processing.semantic.randlanet import RandLANet

            torch.manual_seed(0)
            network = RandLANet(4, 2, encoder_widths=(8, 16), stem_width=4, head_widths=(8,))
            card = ModelCard(
                architecture="randlanet",
                config=network.config,
                classes={
                    "table": "custom",
                    "classes": [
                        {"index": 0, "code": 2, "name": "Ground", "colour": [200, 200, 100]},
                        {"index": 1, "code": 6, "name": "Building", "colour": [220, 60, 50]},
                    ],
                },
                features=("xyz", "height"),
                voxel_size=0.5,
                crop_points=512,
            )
            return save_checkpoint(self.folder / "tiny.pt", network, card)

        return self._once("checkpoint", build)

    def project(self) -> Path:
        """A project folder of two layers and a state like the window saves."""

        def build() -> Path:
            from processing.cloud import PointCloud
            from processing.project import Project, save_project

            rng = np.random.default_rng(5)
            first = PointCloud(
                rng.normal(size=(300, 3)) + [500_000.0, 4_000_000.0, 10.0],
                fields={"truth": rng.integers(1, 4, 300).astype(np.int32)},
                name="scan",
            )
            second = PointCloud(rng.normal(size=(120, 3)), name="clean")
            state = {
                "version": 1,
                "layers": [
                    {"name": "scan", "visible": True, "colour_by": None, "operation": "open",
                     "parent": None},
                    {"name": "clean", "visible": True, "colour_by": None,
                     "operation": "voxel", "parent": 0},
                ],
                "current": 1,
                "point_size": 2.0,
                "parameters": {},
                "class_colours": {"truth": {"1": "#ff0000", "2": "#00ff00"}},
                "hidden_classes": {"truth": [3]},
                "history": [],
            }  # fmt: skip
            return save_project(self.folder / "survey", Project((first, second), state))

        return self._once("project", build)
