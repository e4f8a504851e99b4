"""Benchmark: load an N-point LAZ with read_scan against plain laspy.

Generates a building-like LAZ (ground, four facades, a roof and some
vegetation, at UTM coordinates with rgb, intensity and classification), then
loads it in fresh subprocesses, measuring wall time and peak resident memory
(the child's ``VmHWM``, its own ``ru_maxrss`` where /proc is missing) for:

* ``read_scan``: BuildScan's reader (local float64 coordinates + all fields);
* ``laspy``: the peer, ``laspy.read(path)`` + ``np.column_stack((las.x, las.y, las.z))``.

Run::

    .venv/bin/python benchmarks/bench_load.py                 # 10 million points
    .venv/bin/python benchmarks/bench_load.py --points 1000000 --keep
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from processing.classes import ASPRS_CLASS_NAMES  # noqa: E402
from processing.cloud import PointCloud  # noqa: E402
from processing.io import write_scan  # noqa: E402

_CHILD_PREFIX = """
import json, resource, sys, time
sys.path.insert(0, {repo!r})
import numpy as np
path = {path!r}
"""
_OURS = """
from processing.io import read_scan
start = time.perf_counter()
cloud = read_scan(path)
elapsed = time.perf_counter() - start
n = len(cloud)
"""
_PEER = """
import laspy
start = time.perf_counter()
las = laspy.read(path)
xyz = np.column_stack((las.x, las.y, las.z))
elapsed = time.perf_counter() - start
n = len(xyz)
"""
_CHILD_SUFFIX = """
# VmHWM is this process image's own peak RSS; ru_maxrss would include the
# parent's peak (Linux carries it over fork and exec), i.e. the generator's.
try:
    with open("/proc/self/status") as status:
        peak_mb = next(int(l.split()[1]) for l in status if l.startswith("VmHWM")) / 1024.0
except (OSError, StopIteration):
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
print(json.dumps({"seconds": elapsed, "peak_mb": peak_mb, "points": n}))
"""


def make_building_scan(n_points: int, seed: int = 0) -> PointCloud:
    """A synthetic building scan: 30 % ground, 45 % facades, 15 % roof, 10 % trees."""
    rng = np.random.default_rng(seed)
    width, depth, height = 40.0, 25.0, 18.0
    counts = (np.array([0.30, 0.45, 0.15, 0.10]) * n_points).astype(int)
    counts[0] += n_points - counts.sum()
    parts, classes = [], []

    ground = np.column_stack(
        [
            rng.uniform(-30, 70, counts[0]),
            rng.uniform(-30, 55, counts[0]),
            rng.normal(0, 0.02, counts[0]),
        ]
    )
    parts.append(ground)
    classes.append(np.full(counts[0], 2, np.uint8))

    along = rng.uniform(0, 2 * (width + depth), counts[1])
    z = rng.uniform(0, height, counts[1])
    x = np.where(along < width, along, np.where(along < width + depth, width, 0.0))
    y = np.where(along < width, 0.0, np.where(along < width + depth, along - width, depth))
    back = (along >= width + depth) & (along < 2 * width + depth)
    x = np.where(back, along - width - depth, x)
    y = np.where(back, depth, y)
    left = along >= 2 * width + depth
    x = np.where(left, 0.0, x)
    y = np.where(left, along - 2 * width - depth, y)
    facade = np.column_stack([x, y, z]) + rng.normal(0, 0.003, (counts[1], 3))
    parts.append(facade)
    classes.append(np.full(counts[1], 6, np.uint8))

    rx, ry = rng.uniform(0, width, counts[2]), rng.uniform(0, depth, counts[2])
    roof_z = height + 4.0 * (1 - np.abs(ry - depth / 2) / (depth / 2))
    parts.append(np.column_stack([rx, ry, roof_z]))
    classes.append(np.full(counts[2], 6, np.uint8))

    centres = rng.uniform([-25, -25], [65, -5], (20, 2))
    pick = rng.integers(0, 20, counts[3])
    trees = np.column_stack(
        [centres[pick] + rng.normal(0, 2.0, (counts[3], 2)), rng.uniform(1, 12, counts[3])]
    )
    parts.append(trees)
    classes.append(np.full(counts[3], 5, np.uint8))

    local = np.concatenate(parts)
    labels = np.concatenate(classes)
    palette = np.array([[0, 0, 0]] * 7, np.uint8)
    palette[2], palette[5], palette[6] = (120, 100, 80), (40, 140, 40), (200, 190, 170)
    rgb = np.clip(palette[labels].astype(np.int16) + rng.integers(-20, 21, (n_points, 3)), 0, 255)
    intensity = rng.gamma(4.0, 3000.0, n_points).clip(0, 65535).astype(np.float32)
    order = rng.permutation(n_points)  # scanners interleave surfaces
    shift = np.array([500000.0, 5000000.0, 0.0])
    return PointCloud(
        points=local[order] + np.array([12.345, 67.891, 102.5]),
        shift=shift,
        fields={
            "rgb": rgb[order].astype(np.uint8),
            "intensity": np.rint(intensity[order]),
            "classification": labels[order],
        },
        class_names={"classification": ASPRS_CLASS_NAMES},
        name="bench",
    )


def measure(body: str, path: Path) -> dict:
    code = _CHILD_PREFIX.format(repo=str(REPO), path=str(path)) + body + _CHILD_SUFFIX
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False
    )
    if result.returncode != 0:
        raise RuntimeError(result.stderr)
    return json.loads(result.stdout.strip().splitlines()[-1])


def write_building_laz(points: int, folder: Path) -> Path:
    """Generate the benchmark scan and write it as LAZ in ``folder``; prints the cost."""
    path = folder / f"building_{points}.laz"
    start = time.perf_counter()
    cloud = make_building_scan(points)
    write_scan(cloud, path)
    del cloud
    print(
        f"generated {points:,} points -> {path} "
        f"({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - start:.1f} s"
    )
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10_000_000)
    parser.add_argument("--keep", action="store_true", help="keep the generated LAZ")
    parser.add_argument("--repeat", type=int, default=2, help="runs per reader (best time kept)")
    args = parser.parse_args()

    folder = Path(tempfile.mkdtemp(prefix="buildscan_bench_"))
    try:
        path = write_building_laz(args.points, folder)
        results: dict[str, list[dict]] = {"read_scan": [], "laspy": []}
        for _ in range(args.repeat):
            results["laspy"].append(measure(_PEER, path))
            results["read_scan"].append(measure(_OURS, path))
        rows = {
            name: (min(r["seconds"] for r in runs), max(r["peak_mb"] for r in runs))
            for name, runs in results.items()
        }
        print(f"\n{'reader':<12}{'time (s)':>10}{'peak RSS (MB)':>16}{'Mpts/s':>9}")
        for name, (seconds, peak) in rows.items():
            print(f"{name:<12}{seconds:>10.2f}{peak:>16.0f}{args.points / seconds / 1e6:>9.2f}")
        ours, peer = rows["read_scan"], rows["laspy"]
        print(
            f"\nread_scan / laspy: time x{ours[0] / peer[0]:.2f}, "
            f"peak memory x{ours[1] / peer[1]:.2f}"
        )
        print("(read_scan also returns rgb, intensity, classification and the other fields)")
    finally:
        if args.keep:
            print(f"kept {path}")
        else:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
