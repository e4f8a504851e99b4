"""The make-scenes command: labelled, scanned site or facade scenes for training."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from app.cli.arguments import UsageError, positive_int
from app.cli.steps import class_histogram


def add_scenes_parser(commands, common: argparse.ArgumentParser) -> None:
    """Add ``make-scenes`` to the subcommands."""
    parser = commands.add_parser(
        "make-scenes",
        parents=[common],
        help="write labelled, scanned construction-site or facade scenes (training data)",
        description="Builds random scenes (PAPERS.md §3 site classes or §5 facade classes) from "
        "meshes and scans them with a simulated terrestrial scanner from several stations "
        "(occlusion, range noise, density falling with range). Writes DIR/KIND_scene_SEED.laz "
        "with the class codes in 'classification' (LAS 1.4), colours, intensity and fields "
        "'semantic_object' and 'scan_station'. Scene i uses seed SEED + i.",
    )
    parser.add_argument("--kind", choices=("site", "facade"), default="site")
    parser.add_argument("--count", type=positive_int, default=1, metavar="N", help="scenes")
    parser.add_argument(
        "--points",
        type=positive_int,
        default=150_000,
        metavar="N",
        help="points per scene (1,000 to 5,000,000; default 150,000)",
    )
    parser.add_argument(
        "--stations",
        type=positive_int,
        metavar="S",
        help="scanner stations per scene (default 5 for a site, 4 for a facade)",
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="first seed (default 0)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.set_defaults(run=run_make_scenes, summary=summarise_make_scenes)


def run_make_scenes(args: argparse.Namespace) -> dict[str, Any]:
    from processing.errors import ScanWriteError
    from processing.io import write_scan
    from processing.semantic.classes import class_table
    from processing.semantic.scenes import SEMANTIC_TRUTH, SceneParams, generate_scene

    if args.seed < 0:
        raise UsageError(f"--seed must be zero or positive, got {args.seed}.")
    params = SceneParams(kind=args.kind, n_points=args.points, stations=args.stations)
    folder = Path(args.out)
    if folder.exists() and not folder.is_dir():
        raise ScanWriteError(folder, "is a file, not a folder.")
    if not folder.exists():
        if not folder.parent.is_dir():
            raise ScanWriteError(folder, f"the folder {folder.parent} does not exist.")
        folder.mkdir()
    start = time.perf_counter()
    files = []
    for offset in range(args.count):
        seed = args.seed + offset
        began = time.perf_counter()
        cloud = generate_scene(params=params, rng=seed)
        cloud = cloud.replace(name=f"{args.kind}_scene_{seed:03d}")
        target = folder / f"{cloud.name}.laz"
        written = write_scan(cloud, target, label_field=SEMANTIC_TRUTH)
        files.append(
            {
                "path": str(written),
                "seed": seed,
                "points": len(cloud),
                "classes": class_histogram(cloud.fields[SEMANTIC_TRUTH]),
                "seconds": time.perf_counter() - began,
            }
        )
    return {
        "kind": args.kind,
        "out": str(folder),
        "count": len(files),
        "label_field": "classification",
        "class_names": {str(code): name for code, name in class_table(args.kind).names.items()},
        "files": files,
        "seconds": time.perf_counter() - start,
    }


def summarise_make_scenes(result: dict[str, Any]) -> str:
    names = result["class_names"]
    total: dict[str, int] = {}
    for entry in result["files"]:
        for code, count in entry["classes"].items():
            total[code] = total.get(code, 0) + count
    points = sum(total.values()) or 1
    shares = ", ".join(
        f"{names.get(code, code)} {100.0 * count / points:.1f}%"
        for code, count in sorted(total.items(), key=lambda item: int(item[0]))
    )
    return "\n".join(
        [
            f"wrote {result['count']} {result['kind']} scenes to {result['out']} "
            f"({points:,} points, {result['seconds']:.1f} s); labels in 'classification'",
            f"classes: {shares}",
        ]
    )
