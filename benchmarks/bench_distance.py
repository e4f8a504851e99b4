"""Benchmark: exact scan-to-mesh distances against Open3D's sampled cloud-to-cloud distance.

The site: a dome (Open3D ``create_sphere``, radius 10 m, ~99k triangles) on a
60 x 60 m ground grid (800 triangles), ~100k triangles in all, two elements.
The scan: N points sampled on that surface with 1 cm noise, 2 % of them lifted
up to 1 m (stray objects), in shuffled order (neither method gets a
pre-sorted scan).

1. ``N`` scan points (default 1M), same process, same inputs:

   * BuildScan ``compute_distance_map`` against the mesh: exact point-to-
     triangle distances (+ nearest element), time includes the BVH build;
     also without elements (distance only) and signed;
   * Open3D ``PointCloud.compute_point_cloud_distance`` against 1M points
     sampled from the mesh (the sampling itself not timed; its KD-tree build
     is inside the call): approximate, never below the exact distance.

   Median of ``--repeats`` runs, ratios and the sampled method's error.

2. ``--points 10000000``: the same for 10M points; the BuildScan run happens
   in a fresh child process that loads the scan from a ``.npy`` file and
   reports its peak resident memory (``VmHWM``) and a progress bar. The peer
   is skipped at this size unless ``--peer``.

Run from the repository root::

    .venv/bin/python benchmarks/bench_distance.py                    # 1M points
    .venv/bin/python benchmarks/bench_distance.py --points 10000000  # memory run

Targets: >= 3x faster than the peer at 1M points; < 3 GB peak at 10M.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from processing.cloud import PointCloud  # noqa: E402
from processing.distance import DistanceParams, _spatial_order, compute_distance_map  # noqa: E402
from processing.models import DesignModel, ModelElement  # noqa: E402

SPHERE_RESOLUTION = 158  # 99,224 triangles
GROUND_CELLS = 20  # 20 x 20 cells x 2 = 800 triangles


def site_mesh():
    """The dome-on-ground site as one Open3D mesh and the per-triangle element."""
    import open3d as o3d

    dome = o3d.geometry.TriangleMesh.create_sphere(radius=10.0, resolution=SPHERE_RESOLUTION)
    dome.translate((0.0, 0.0, 10.0))
    ticks = np.linspace(-30.0, 30.0, GROUND_CELLS + 1)
    gx, gy = np.meshgrid(ticks, ticks, indexing="ij")
    ground_vertices = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    n = GROUND_CELLS + 1
    i, j = np.meshgrid(np.arange(GROUND_CELLS), np.arange(GROUND_CELLS), indexing="ij")
    a = (i * n + j).ravel()
    ground_triangles = np.vstack(
        [np.column_stack([a, a + n, a + n + 1]), np.column_stack([a, a + n + 1, a + 1])]
    )
    dome_vertices = np.asarray(dome.vertices)
    vertices = np.vstack([dome_vertices, ground_vertices])
    triangles = np.vstack([np.asarray(dome.triangles), ground_triangles + len(dome_vertices)])
    element = np.concatenate(
        [np.zeros(len(dome.triangles), np.int32), np.ones(len(ground_triangles), np.int32)]
    )
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles)
    )
    return mesh, element


def site_model(with_elements: bool = True) -> DesignModel:
    mesh, element = site_mesh()
    elements = (
        ModelElement(0, "Dome", "IfcBuildingElementProxy", ""),
        ModelElement(1, "Ground", "IfcSlab", ""),
    )
    return DesignModel.from_global(
        np.asarray(mesh.vertices),
        np.asarray(mesh.triangles),
        element if with_elements else None,
        elements if with_elements else (),
        name="site",
    )


def site_scan(n_points: int, seed: int = 0) -> np.ndarray:
    import open3d as o3d

    rng = np.random.default_rng(seed)
    mesh, _ = site_mesh()
    o3d.utility.random.seed(seed)
    points = np.asarray(mesh.sample_points_uniformly(n_points).points)
    points += rng.normal(0.0, 0.01, points.shape)
    lifted = rng.random(n_points) < 0.02
    points[lifted, 2] += rng.uniform(0.0, 1.0, lifted.sum())
    return points[rng.permutation(n_points)]


def _timed(function, repeats: int):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


_CHILD = """
import json, sys, time
import numpy as np
sys.path.insert(0, {repo!r})
sys.path.insert(0, {bench!r})
from bench_distance import site_model
from processing.cloud import PointCloud
from processing.distance import compute_distance_map
points = np.load({scan!r})
cloud = PointCloud(points)
del points
model = site_model()
state = {{"last": -1}}
def progress(fraction, message):
    step = int(fraction * 40)
    if step != state["last"]:
        state["last"] = step
        sys.stderr.write("\\r[" + "#" * step + "." * (40 - step) + f"] {{fraction * 100:5.1f}} %")
        sys.stderr.flush()
start = time.perf_counter()
result = compute_distance_map(cloud, model, progress=progress)
seconds = time.perf_counter() - start
sys.stderr.write("\\n")
with open("/proc/self/status") as status:
    peak = next(int(l.split()[1]) for l in status if l.startswith("VmHWM")) / 1024.0
print(json.dumps({{"seconds": seconds, "peak_mb": peak, "median": result.summary()["median"]}}))
"""


def memory_run(points: np.ndarray) -> dict:
    """compute_distance_map in a fresh process: seconds and peak resident memory."""
    with tempfile.TemporaryDirectory() as folder:
        scan = str(Path(folder) / "scan.npy")
        np.save(scan, points)
        code = _CHILD.format(repo=str(REPO), bench=str(REPO / "benchmarks"), scan=scan)
        done = subprocess.run(
            [sys.executable, "-c", code], check=True, stdout=subprocess.PIPE, text=True
        )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--reference-points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--peer", action="store_true", help="run the peer above 2M points too")
    args = parser.parse_args()

    import open3d as o3d

    model = site_model()
    bare = site_model(with_elements=False)
    points = site_scan(args.points)
    cloud = PointCloud(points)
    print(
        f"site mesh: {model.n_triangles:,} triangles (2 elements); scan: {len(cloud):,} points, "
        f"1 cm noise, 2 % lifted, shuffled; Open3D threads: automatic"
    )

    run_peer = args.peer or args.points <= 2_000_000
    rows = []
    t_elem, elem = _timed(lambda: compute_distance_map(cloud, model), args.repeats)
    rows.append(("BuildScan exact, + nearest element", t_elem))
    t_bare, exact = _timed(lambda: compute_distance_map(cloud, bare), args.repeats)
    rows.append(("BuildScan exact, distance only", t_bare))
    t_signed, _ = _timed(
        lambda: compute_distance_map(cloud, bare, DistanceParams(signed=True)), args.repeats
    )
    rows.append(("BuildScan exact, signed", t_signed))
    if run_peer:
        mesh, _ = site_mesh()
        o3d.utility.random.seed(1)
        start = time.perf_counter()
        reference = mesh.sample_points_uniformly(args.reference_points)
        t_sample = time.perf_counter() - start
        scan_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        t_peer, peer = _timed(
            lambda: np.asarray(scan_pcd.compute_point_cloud_distance(reference)), args.repeats
        )
        error = peer - exact.distance
        # The same peer on the scan in BuildScan's query order (that sort not counted),
        # to show how much of the gap is the ordering rather than BVH vs KD-tree.
        lo, hi = points.min(axis=0), points.max(axis=0)
        sorted_pcd = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(points[_spatial_order(points, lo, hi)])
        )
        t_peer_sorted, _ = _timed(
            lambda: sorted_pcd.compute_point_cloud_distance(reference), args.repeats
        )
    print()
    print(f"| {args.points:,} points vs {model.n_triangles:,} triangles | time [s] | peer / ours |")
    print("|---|---:|---:|")
    for label, seconds in rows:
        ratio = f"{t_peer / seconds:.1f}x faster" if run_peer else "-"
        print(f"| {label} | {seconds:.2f} | {ratio} |")
    if run_peer:
        print(
            f"| Open3D compute_point_cloud_distance, {args.reference_points:,} samples "
            f"(+{t_sample:.2f} s sampling, not counted) | {t_peer:.2f} | 1.0 |"
        )
        print(
            f"| the same Open3D call on the spatially sorted scan | {t_peer_sorted:.2f} | "
            f"{t_peer / t_peer_sorted:.1f}x faster |"
        )
        print()
        print(
            "sampled - exact distance [mm]: median "
            f"{np.median(error) * 1e3:.2f}, p99 {np.percentile(error, 99) * 1e3:.2f}, "
            f"max {error.max() * 1e3:.2f}, min {error.min() * 1e3:.4f} "
            "(the sampled distance overestimates)"
        )
    summary = elem.summary()
    print(
        f"exact median {summary['median'] * 1e3:.2f} mm, p95 {summary['p95'] * 1e3:.1f} mm; "
        f"nearest element counts {np.bincount(elem.nearest_element).tolist()}"
    )

    print()
    memory = memory_run(points)
    print(
        f"fresh process, {args.points:,} points: compute_distance_map {memory['seconds']:.2f} s, "
        f"peak memory {memory['peak_mb']:,.0f} MB (limit 3,000 MB: "
        f"{'ok' if memory['peak_mb'] < 3000 else 'OVER'})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
