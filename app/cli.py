"""BuildScan's command line: open the GUI, or run one processing step headless.

``buildscan`` (or ``python main.py``) with no arguments opens the window;
with file names it opens the window on those files. The subcommands run the
processing core without importing Qt or pyvista, so they start fast and work
on a server::

    buildscan info scan.laz
    buildscan preprocess scan.laz --voxel 0.01 --sor 20,2 --smooth 0.02 --out clean.laz
    buildscan planes clean.laz --distance 0.05 --heights 0.5,3.0 --out classes.laz
    buildscan compare classes.laz --pred classification --truth truth

Each subcommand takes ``--json`` to print exactly one JSON object on stdout
(figures, timings in seconds, output paths); otherwise it prints a short
summary. Expected problems (unreadable file, bad parameter, unknown field)
exit with status 2 and one line on stderr; unexpected ones exit with 1 and
suggest ``--debug`` for the traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from processing.units import UNITS_PER_METRE

PROG = "buildscan"
COMMANDS = ("info", "preprocess", "planes", "compare", "generate", "distance")

EXIT_OK = 0
EXIT_UNEXPECTED = 1
EXIT_USAGE = 2


class UsageError(Exception):
    """A command-line mistake found after parsing (e.g. an unknown field name)."""


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message instead of usage + message."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {message} (see '{self.prog} --help')\n")
        raise SystemExit(EXIT_USAGE)


# --- argument types -------------------------------------------------------------------------
def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected zero or a positive number, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability between 0 and 1, got {text!r}")
    return value


def _sor_pair(text: str) -> tuple[int, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected K,ALPHA such as 20,2.0, got {text!r}")
    try:
        k = int(parts[0])
        alpha = float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K,ALPHA such as 20,2.0, got {text!r}") from None
    if k < 1 or not math.isfinite(alpha) or alpha <= 0:
        raise argparse.ArgumentTypeError(
            f"expected K >= 1 neighbours and a positive ALPHA, got {text!r}"
        )
    return k, alpha


def _height_list(text: str) -> tuple[float, ...]:
    if text.strip().lower() in ("", "none"):
        return ()
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected heights separated by commas such as 0.5,3.0, got {text!r}"
        ) from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"heights must be finite numbers, got {text!r}")
    return values


def _code_list(text: str) -> tuple[int, ...]:
    if text.strip() == "":
        return ()
    try:
        return tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected class codes separated by commas such as 0,7, got {text!r}"
        ) from None


# --- output -----------------------------------------------------------------------------------
def _jsonable(value: Any) -> Any:
    """numpy scalars/arrays, paths and tuples to plain JSON; NaN and infinity to null."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating | float):
        number = float(value)
        return number if math.isfinite(number) else None
    if isinstance(value, Path):
        return str(value)
    return value


def _emit(args: argparse.Namespace, result: dict[str, Any], summary: Callable[[dict], str]) -> None:
    if args.json:
        sys.stdout.write(json.dumps(_jsonable(result)) + "\n")
    else:
        sys.stdout.write(summary(result).rstrip("\n") + "\n")


def _fmt(value: float) -> str:
    return f"{value:.6g}"


# --- shared steps ----------------------------------------------------------------------------
def _read(path: str):
    from processing.io import read_scan

    return read_scan(Path(path))


def _check_output(path: str) -> None:
    """Refuse an output format we cannot write before any (long) processing."""
    from processing.errors import ScanWriteError
    from processing.io import WRITE_EXTENSIONS

    target = Path(path)
    if target.suffix.lower() not in WRITE_EXTENSIONS:
        raise ScanWriteError(
            target,
            f"cannot write '{target.suffix or '(no extension)'}' files; "
            f"choose one of {', '.join(WRITE_EXTENSIONS)}.",
        )
    if not target.parent.is_dir():
        raise ScanWriteError(target, f"the folder {target.parent} does not exist.")


def _format_of(path: str | Path) -> str:
    suffixes = [s.lower().lstrip(".") for s in Path(path).suffixes]
    return suffixes[-1] if suffixes else ""


def _field(cloud, name: str, path: str) -> np.ndarray:
    if name not in cloud.fields:
        available = ", ".join(sorted(cloud.fields)) or "none"
        raise UsageError(f"{path} has no field '{name}' (its fields: {available}).")
    return np.asarray(cloud.fields[name])


def _class_field(cloud) -> str | None:
    from processing.cloud import CLASSIFICATION

    if CLASSIFICATION in cloud.fields and cloud.fields[CLASSIFICATION].ndim == 1:
        return CLASSIFICATION
    labels = cloud.label_field_names()
    return labels[0] if labels else None


def _histogram(values: np.ndarray) -> dict[str, int]:
    codes, counts = np.unique(np.asarray(values), return_counts=True)
    return {str(int(c)): int(n) for c, n in zip(codes, counts, strict=True)}


# --- info ------------------------------------------------------------------------------------
def _run_info(args: argparse.Namespace) -> dict[str, Any]:
    start = time.perf_counter()
    cloud = _read(args.file)
    seconds = time.perf_counter() - start
    lo, hi = cloud.global_bounds()
    class_field = _class_field(cloud)
    classes = _histogram(cloud.fields[class_field]) if class_field else {}
    return {
        "file": str(Path(args.file)),
        "format": _format_of(args.file),
        "points": len(cloud),
        "bounds": {"min": lo, "max": hi},
        "shift": cloud.shift,
        "fields": {
            name: {"dtype": str(values.dtype), "shape": list(values.shape)}
            for name, values in cloud.fields.items()
        },
        "class_field": class_field,
        "classes": classes,
        "class_names": {k: dict(v) for k, v in cloud.class_names.items()},
        "notes": list(cloud.notes),
        "seconds": seconds,
    }


def _summarise_info(result: dict[str, Any]) -> str:
    lo, hi = result["bounds"]["min"], result["bounds"]["max"]
    lines = [
        f"{result['file']} ({result['format']}): {result['points']:,} points",
        "bounds: " + " .. ".join("(" + ", ".join(f"{v:.3f}" for v in c) + ")" for c in (lo, hi)),
        "shift: (" + ", ".join(f"{v:.3f}" for v in result["shift"]) + ")",
        "fields: "
        + (
            ", ".join(
                f"{k} {v['dtype']}{tuple(v['shape'][1:]) or ''}"
                for k, v in result["fields"].items()
            )
            or "none"
        ),
    ]
    if result["classes"]:
        counts = ", ".join(f"{code}: {n:,}" for code, n in result["classes"].items())
        lines.append(f"classes ({result['class_field']}): {counts}")
    lines.extend(f"note: {note}" for note in result["notes"])
    return "\n".join(lines)


# --- preprocess ------------------------------------------------------------------------------
def _run_preprocess(args: argparse.Namespace) -> dict[str, Any]:
    from processing.io import write_scan
    from processing.preprocess import (
        OutlierParams,
        SmoothingParams,
        VoxelParams,
        remove_statistical_outliers,
        smooth_gaussian,
        voxel_downsample,
    )

    # Validate every parameter before the (possibly long) read.
    voxel = VoxelParams(args.voxel) if args.voxel is not None else None
    sor = OutlierParams(k=args.sor[0], alpha=args.sor[1]) if args.sor is not None else None
    smooth = SmoothingParams(sigma=args.smooth) if args.smooth is not None else None

    _check_output(args.out)
    total_start = time.perf_counter()
    start = time.perf_counter()
    cloud = _read(args.file)
    read_seconds = time.perf_counter() - start
    points_in = len(cloud)
    steps: list[dict[str, Any]] = []

    def run_step(name: str, parameters: dict[str, Any], operation) -> None:
        nonlocal cloud
        before = len(cloud)
        began = time.perf_counter()
        cloud = operation(cloud)
        steps.append(
            {
                "step": name,
                "parameters": parameters,
                "points_in": before,
                "points_out": len(cloud),
                "seconds": time.perf_counter() - began,
            }
        )

    if voxel is not None:
        run_step(
            "voxel",
            {"voxel_size": voxel.voxel_size, "reduce": voxel.reduce},
            lambda c: voxel_downsample(c, voxel),
        )
    if sor is not None:
        run_step(
            "sor",
            {"k": sor.k, "alpha": sor.alpha},
            lambda c: remove_statistical_outliers(c, sor).cloud,
        )
    if smooth is not None:
        # A segmented cloud is smoothed class by class (PAPERS.md §1 smooths the
        # segmented cloud), so a wall is never blurred into the floor.
        label_field = "building_class" if cloud.has("building_class") else None
        run_step(
            "smooth",
            {"sigma": smooth.sigma, "radius": smooth.radius, "labels": label_field},
            lambda c: smooth_gaussian(
                c, smooth, labels=c.fields[label_field] if label_field else None
            ),
        )
    start = time.perf_counter()
    out = write_scan(cloud, Path(args.out))
    write_seconds = time.perf_counter() - start
    return {
        "file": str(Path(args.file)),
        "points_in": points_in,
        "points_out": len(cloud),
        "steps": steps,
        "read_seconds": read_seconds,
        "write_seconds": write_seconds,
        "seconds": time.perf_counter() - total_start,
        "out": str(out),
    }


def _summarise_preprocess(result: dict[str, Any]) -> str:
    lines = [f"{result['file']}: {result['points_in']:,} points"]
    for step in result["steps"]:
        lines.append(
            f"  {step['step']:<7} {step['points_in']:>12,} -> {step['points_out']:>12,} points"
            f"  ({step['seconds']:.2f} s)"
        )
    lines.append(
        f"wrote {result['points_out']:,} points to {result['out']} ({result['seconds']:.2f} s)"
    )
    return "\n".join(lines)


# --- planes ----------------------------------------------------------------------------------
def _run_planes(args: argparse.Namespace) -> dict[str, Any]:
    from processing.building import BuildingParams, segment_building
    from processing.io import write_scan
    from processing.ransac import PlaneParams

    plane_kwargs = {
        key: value
        for key, value in {
            "confidence": args.confidence,
            "max_iterations": args.max_iterations,
            "min_inliers": args.min_inliers,
            "max_planes": args.max_planes,
        }.items()
        if value is not None
    }
    units_per_metre = UNITS_PER_METRE[args.units]
    building_kwargs: dict[str, Any] = {"ground_model": args.ground}
    # The sliver guard is a length in metres (PAPERS.md gives none; 0.5 m keeps
    # columns whole); in other scene units it scales with them.
    building_kwargs["min_plane_width"] = (
        args.min_width if args.min_width is not None else 0.5 * units_per_metre
    )
    # Fail on bad parameters before the (possibly long) read.
    PlaneParams(
        **({"distance_threshold": args.distance} if args.distance is not None else {}),
        **plane_kwargs,
    )
    BuildingParams(height_thresholds=args.heights or (), **building_kwargs)

    _check_output(args.out)
    total_start = time.perf_counter()
    start = time.perf_counter()
    cloud = _read(args.file)
    read_seconds = time.perf_counter() - start

    distance, heights = args.distance, args.heights
    suggested = None
    suggest_seconds = 0.0
    if args.suggest or distance is None or heights is None:
        from processing.thresholds import suggest_thresholds

        start = time.perf_counter()
        suggestion = suggest_thresholds(
            cloud.points, rng=args.seed, units_per_metre=units_per_metre, ground_model=args.ground
        )
        suggest_seconds = time.perf_counter() - start
        suggested = {
            "distance_threshold": float(suggestion.distance_threshold),
            "height_thresholds": [float(h) for h in suggestion.height_thresholds],
            "noise_level": float(suggestion.noise_level),
        }
        # Values the user gave win; the suggestion fills the rest.
        if distance is None:
            distance = float(suggestion.distance_threshold)
        if heights is None:
            heights = tuple(float(h) for h in suggestion.height_thresholds)

    params = BuildingParams(
        planes=PlaneParams(distance_threshold=distance, **plane_kwargs),
        height_thresholds=tuple(heights),
        **building_kwargs,
    )
    start = time.perf_counter()
    segmentation = segment_building(cloud.points, params, rng=args.seed)
    segment_seconds = time.perf_counter() - start

    labels = np.asarray(segmentation.labels)
    plane_id = np.asarray(segmentation.planes.plane_id)
    class_names = {int(c): str(n) for c, n in segmentation.class_names.items()}
    labelled = cloud.with_field("building_class", labels, class_names=class_names).with_field(
        "plane_id", plane_id
    )
    start = time.perf_counter()
    out = write_scan(labelled, Path(args.out), label_field="building_class")
    write_seconds = time.perf_counter() - start

    shift = cloud.shift
    planes = []
    kinds = tuple(segmentation.plane_kind)
    on_plane = plane_id >= 0
    n_planes = len(segmentation.planes.planes)
    members = np.maximum(np.bincount(plane_id[on_plane], minlength=n_planes), 1)
    centroids = (
        np.column_stack(
            [
                np.bincount(
                    plane_id[on_plane], weights=cloud.points[on_plane, axis], minlength=n_planes
                )
                for axis in range(3)
            ]
        ).reshape(n_planes, 3)
        / members[:, None]
        + shift
    )
    for index, plane in enumerate(segmentation.planes.planes):
        normal = np.asarray(plane.normal, dtype=np.float64)
        # n·x_local + d_local = 0 with x_local = x_global - shift.
        offset = float(plane.offset) - float(normal @ shift)
        planes.append(
            {
                "normal": normal,
                "offset": offset,
                "offset_local": float(plane.offset),
                "centroid": centroids[index],
                "inliers": int(plane.inlier_count),
                "rmse": float(plane.rmse),
                "kind": kinds[index] if index < len(kinds) else None,
            }
        )
    codes, counts = np.unique(labels, return_counts=True)
    classes = {
        class_names.get(int(c), str(int(c))): int(n) for c, n in zip(codes, counts, strict=True)
    }
    return {
        "file": str(Path(args.file)),
        "points": len(cloud),
        "distance": distance,
        "ground": args.ground,
        "units": args.units,
        "heights": list(heights),
        "distance_source": "given" if args.distance is not None else "suggested",
        "heights_source": "given" if args.heights is not None else "suggested",
        "suggested": suggested,
        "planes": planes,
        "classes": classes,
        "read_seconds": read_seconds,
        "suggest_seconds": suggest_seconds,
        "segment_seconds": segment_seconds,
        "write_seconds": write_seconds,
        "seconds": time.perf_counter() - total_start,
        "out": str(out),
    }


def _summarise_planes(result: dict[str, Any]) -> str:
    heights = ", ".join(_fmt(h) for h in result["heights"]) or "none"
    lines = [
        f"{result['file']}: {result['points']:,} points",
        f"distance threshold {_fmt(result['distance'])} ({result['distance_source']}), "
        f"height thresholds {heights} ({result['heights_source']})",
        f"{len(result['planes'])} planes:",
    ]
    for index, plane in enumerate(result["planes"]):
        normal = ", ".join(f"{v:+.3f}" for v in plane["normal"])
        centre = ", ".join(f"{v:.3f}" for v in plane["centroid"])
        lines.append(
            f"  {index:>3}: normal ({normal}) through ({centre})  "
            f"{plane['inliers']:,} inliers, rmse {_fmt(plane['rmse'])}"
        )
    lines.append("classes: " + ", ".join(f"{k}: {v:,}" for k, v in result["classes"].items()))
    lines.append(f"wrote {result['out']} ({result['seconds']:.2f} s)")
    return "\n".join(lines)


# --- compare ---------------------------------------------------------------------------------
def _run_compare(args: argparse.Namespace) -> dict[str, Any]:
    start = time.perf_counter()
    cloud = _read(args.file)
    predicted = _field(cloud, args.pred, args.file)
    truth = _field(cloud, args.truth, args.file)
    from processing.metrics import compare_labels

    comparison = compare_labels(predicted, truth, ignore=args.ignore or None)
    scores = comparison.to_dict()
    names = {**cloud.class_names.get(args.pred, {}), **cloud.class_names.get(args.truth, {})}
    result = {
        "file": str(Path(args.file)),
        "pred": args.pred,
        "truth": args.truth,
        "ignore": list(args.ignore),
        # Short names as in PAPERS.md §3 tables; the long ones follow from to_dict().
        "oa": scores["overall_accuracy"],
        "macc": scores["mean_class_accuracy"],
        "miou": scores["mean_iou"],
        "class_names": {str(c): names[c] for c in comparison.classes if c in names},
    }
    result.update(scores)
    result["seconds"] = time.perf_counter() - start
    return result


def _summarise_compare(result: dict[str, Any]) -> str:
    lines = [f"{result['file']}: {result['pred']} against {result['truth']}"]
    for key, label in (
        ("oa", "overall accuracy"),
        ("macc", "mean class accuracy"),
        ("miou", "mean IoU"),
    ):
        if result.get(key) is not None:
            lines.append(f"  {label}: {result[key]:.4f}")
    iou = result.get("iou")
    if isinstance(iou, dict) and iou:
        lines.append(
            "  IoU per class: "
            + ", ".join(f"{k}: {'n/a' if v is None else f'{v:.3f}'}" for k, v in iou.items())
        )
    return "\n".join(lines)


def _run_generate(args: argparse.Namespace) -> dict[str, Any]:
    start = time.perf_counter()
    _check_output(args.out)
    from processing.cloud import PointCloud
    from processing.io import write_scan

    model_path = None
    if args.kind == "site":
        from processing.models import write_obj
        from processing.site import TRUTH_CLASS, generate_site

        model_path = Path(
            args.model or Path(args.out).with_name(Path(args.out).stem + "_design.obj")
        )
        cloud, model = generate_site(
            n_points=args.points, displaced_stack=args.displaced, rng=args.seed, origin=args.origin
        )
        truth_field = TRUTH_CLASS
        write_obj(model, model_path)
    else:
        from processing.synthetic import TRUTH, generate_building

        cloud = generate_building(
            args.points,
            kind=args.kind,
            noise=args.noise,
            outlier_fraction=args.outliers,
            rng=args.seed,
        )
        truth_field = TRUTH
        if args.origin is not None:
            # Survey-style coordinates: the shift is then chosen as on load.
            moved = cloud.points + np.asarray(args.origin, dtype=np.float64)
            cloud = PointCloud.from_global(moved, cloud.fields, class_names=cloud.class_names)
    cloud = cloud.replace(name=Path(args.out).stem)
    out = write_scan(cloud, Path(args.out))
    truth = cloud.fields[truth_field]
    names = cloud.class_names.get(truth_field, {})
    return {
        "kind": args.kind,
        "points": len(cloud),
        "seed": args.seed,
        "noise": args.noise,
        "outliers": args.outliers,
        "shift": cloud.shift,
        "truth_field": truth_field,
        "classes": {
            names.get(int(c), str(int(c))): int(n)
            for c, n in zip(*np.unique(truth, return_counts=True), strict=True)
        },
        "seconds": time.perf_counter() - start,
        "out": out,
        "model": model_path,
    }


def _summarise_generate(result: dict[str, Any]) -> str:
    text = (
        f"{result['out']}: synthetic {result['kind']}, {result['points']:,} points "
        f"(seed {result['seed']}), ground truth in field '{result['truth_field']}'"
    )
    if result["model"] is not None:
        text += f"\ndesign model: {result['model']}"
    return text


def _origin(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected X,Y,Z such as 500000,4100000,0, got {text!r}"
        ) from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z such as 500000,4100000,0, got {text!r}")
    return values


# --- distance ----------------------------------------------------------------------------------
def _threshold_pair(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        values = tuple(float(part) for part in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected CAUTION,DANGER distances such as 0.1,0.5, got {text!r}"
        ) from None
    if len(values) != 2 or not all(math.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(
            f"expected two distances >= 0 such as 0.1,0.5, got {text!r}"
        )
    if not values[0] < values[1]:
        raise argparse.ArgumentTypeError(
            f"the caution distance must be below the danger distance, got {text!r}"
        )
    return values[0], values[1]


def _check_folder(path: str) -> None:
    from processing.errors import ScanWriteError

    target = Path(path)
    if not target.parent.is_dir():
        raise ScanWriteError(target, f"the folder {target.parent} does not exist.")


def _read_reference(path: str, current_shift: np.ndarray):
    """A design model (mesh, IFC) or, for scan formats, a point-cloud reference."""
    from processing.errors import ScanReadError
    from processing.io import read_scan
    from processing.models import MODEL_EXTENSIONS, load_design_model

    target = Path(path)
    suffix = target.suffix.lower()
    # A PLY may hold a mesh or a scan: it is tried as a mesh first.
    if suffix == ".ply":
        try:
            return load_design_model(target, current_shift=current_shift)
        except ScanReadError as mesh_error:
            try:
                return read_scan(target, current_shift=current_shift)
            except ScanReadError:
                raise mesh_error from None
    if suffix in MODEL_EXTENSIONS:
        return load_design_model(target, current_shift=current_shift)
    return read_scan(target, current_shift=current_shift)


def _run_distance(args: argparse.Namespace) -> dict[str, Any]:
    from processing.distance import DistanceParams, compute_distance_map
    from processing.models import DesignModel
    from processing.risk import ObjectParams, RiskThresholds, classify_bands, find_risk_objects

    # Validate every parameter and output before the (possibly long) reads.
    thresholds = RiskThresholds(*args.thresholds)
    distance_params = DistanceParams(signed=args.signed, max_distance=args.max_distance)
    object_params = ObjectParams(min_distance=thresholds.caution, label_field=args.labels)
    if args.out is not None:
        _check_output(args.out)
    for path in (args.objects, args.report):
        if path is not None:
            _check_folder(path)

    total_start = time.perf_counter()
    cloud = _read(args.scan)
    if args.labels is not None:
        _field(cloud, args.labels, args.scan)
    reference = _read_reference(args.model, cloud.shift)
    read_seconds = time.perf_counter() - total_start

    start = time.perf_counter()
    distance_map = compute_distance_map(cloud, reference, distance_params)
    distance_seconds = time.perf_counter() - start
    start = time.perf_counter()
    model = reference if isinstance(reference, DesignModel) else None
    analysis = find_risk_objects(cloud, distance_map, thresholds, object_params, model=model)
    object_seconds = time.perf_counter() - start

    result: dict[str, Any] = {"scan": str(Path(args.scan)), "model": str(Path(args.model))}
    result.update(distance_map.summary())
    result.update(
        {
            "signed": distance_map.signed,
            "points": len(cloud),
            "thresholds": {"caution": thresholds.caution, "danger": thresholds.danger},
            "bands": analysis.bands,
            "objects": [item.to_row() for item in analysis.objects],
            "read_seconds": read_seconds,
            "distance_seconds": distance_seconds,
            "object_seconds": object_seconds,
        }
    )
    if args.out is not None:
        from processing.io import write_scan

        bands = classify_bands(distance_map.distance, thresholds)
        written = cloud.with_field("distance", distance_map.distance).with_field("risk_band", bands)
        result["out"] = write_scan(written, Path(args.out))
    if args.objects is not None:
        from processing.report import write_objects_csv

        result["objects_csv"] = write_objects_csv(analysis, args.objects)
    if args.report is not None:
        from processing.report import plan_views_png, write_html_report

        result["report"] = write_html_report(
            analysis,
            args.report,
            distance_map=distance_map,
            # No 3-D viewport on the command line: plan and elevations drawn by matplotlib.
            screenshots=plan_views_png(
                cloud.points, classify_bands(distance_map.distance, thresholds)
            ),
            title=f"{Path(args.scan).name} against {Path(args.model).name}",
            settings={
                "scan": str(Path(args.scan)),
                "design model": str(Path(args.model)),
                "signed distances": distance_map.signed,
                "maximum distance": "none" if args.max_distance is None else args.max_distance,
                "label field": args.labels or "none",
            },
        )
    result["seconds"] = time.perf_counter() - total_start
    return result


def _summarise_distance(result: dict[str, Any]) -> str:
    kind = "signed" if result["signed"] else "unsigned"
    figures = ", ".join(
        f"{key} {'n/a' if result.get(key) is None else _fmt(result[key])}"
        for key in ("median", "mean", "p95", "max")
    )
    lines = [
        f"{result['scan']} against {result['model']}: {result['points']:,} points, "
        f"{kind} distances {figures}",
        "bands: " + ", ".join(f"{name} {count:,}" for name, count in result["bands"].items()),
        f"{len(result['objects'])} objects off the design",
    ]
    for row in result["objects"][:10]:
        label = row["class_name"] or "object"
        lines.append(
            f"  {row['id']:>3}: {label} ({row['risk_level']} risk, score {row['risk_score']:.2f}), "
            f"{row['n_points']:,} points at ({row['centroid_x']:.2f}, {row['centroid_y']:.2f}, "
            f"{row['centroid_z']:.2f}), median distance {_fmt(row['distance_median'])}"
        )
    for key in ("out", "objects_csv", "report"):
        if key in result:
            lines.append(f"wrote {result[key]}")
    return "\n".join(lines)


# --- parser ----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the subcommands (the GUI form is handled before it)."""
    parser = _Parser(
        prog=PROG,
        usage="%(prog)s [FILE ...]\n       %(prog)s [--debug] COMMAND [options]",
        description="BuildScan: point-cloud workbench for buildings. Without a command, "
        "opens the window (on the FILEs given).",
        epilog="Run 'buildscan COMMAND --help' for a command's options.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of unexpected errors")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    common.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks"
    )
    commands = parser.add_subparsers(
        dest="command", metavar="COMMAND", parser_class=_Parser, prog=PROG
    )

    info = commands.add_parser(
        "info", parents=[common], help="points, bounds, fields and classes of a scan"
    )
    info.add_argument("file", metavar="FILE")
    info.set_defaults(run=_run_info, summary=_summarise_info)

    pre = commands.add_parser(
        "preprocess",
        parents=[common],
        help="voxel downsampling -> outlier removal -> Gaussian smoothing",
        description="Runs the steps given, in the order voxel -> SOR -> smooth (PAPERS.md §1).",
    )
    pre.add_argument("file", metavar="FILE")
    pre.add_argument("--voxel", type=_positive_float, metavar="V", help="voxel edge (scene units)")
    pre.add_argument(
        "--sor",
        type=_sor_pair,
        metavar="K,ALPHA",
        help="statistical outlier removal: K neighbours, ALPHA standard deviations (e.g. 20,2)",
    )
    pre.add_argument(
        "--smooth", type=_positive_float, metavar="SIGMA", help="Gaussian smoothing sigma"
    )
    pre.add_argument("--out", required=True, metavar="OUT", help="output scan file")
    pre.set_defaults(run=_run_preprocess, summary=_summarise_preprocess)

    planes = commands.add_parser(
        "planes",
        parents=[common],
        help="RANSAC planes and height bands: building classes",
        description="Segments the building into planes and height bands (PAPERS.md §1) and "
        "writes the classes as field 'building_class' (LAS/LAZ: classification) and "
        "'plane_id'. Omitted --distance/--heights are suggested from the data.",
    )
    planes.add_argument("file", metavar="FILE")
    planes.add_argument(
        "--distance",
        type=_positive_float,
        metavar="D",
        help="RANSAC distance threshold (scene units; default: suggested from the data)",
    )
    planes.add_argument(
        "--heights",
        type=_height_list,
        metavar="H1,H2,...",
        help="height thresholds above the ground plane ('none' for no bands)",
    )
    planes.add_argument(
        "--min-inliers",
        type=_positive_int,
        metavar="M",
        help="smallest plane (default 50, PAPERS.md §1)",
    )
    planes.add_argument(
        "--max-planes", type=_positive_int, metavar="N", help="most planes extracted (default 30)"
    )
    planes.add_argument(
        "--confidence",
        type=_probability,
        metavar="P",
        help="RANSAC confidence (default 0.95, PAPERS.md §1)",
    )
    planes.add_argument(
        "--max-iterations",
        type=_positive_int,
        metavar="K",
        help="most RANSAC trials per plane (default 1000, PAPERS.md §1)",
    )
    planes.add_argument(
        "--min-width",
        type=_non_negative_float,
        metavar="W",
        help="ignore plane parts narrower than W (scene units; default 0.5 m in --units, 0 = classic RANSAC)",
    )
    planes.add_argument(
        "--ground",
        choices=("plane", "terrain"),
        default="plane",
        help="heights above the floor plane (buildings, TLS; default) or above a terrain "
        "surface (airborne or sloping sites)",
    )
    planes.add_argument(
        "--units",
        choices=tuple(UNITS_PER_METRE),
        default="m",
        help="scene units, for the metre-based defaults (default m; us-ft for US survey feet)",
    )
    planes.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    planes.add_argument(
        "--suggest", action="store_true", help="report thresholds suggested from the data"
    )
    planes.add_argument("--out", required=True, metavar="OUT", help="output scan file")
    planes.set_defaults(run=_run_planes, summary=_summarise_planes)

    compare = commands.add_parser(
        "compare",
        parents=[common],
        help="accuracy of a label field against a ground-truth field",
    )
    compare.add_argument("file", metavar="FILE")
    compare.add_argument("--pred", required=True, metavar="FIELD", help="predicted label field")
    compare.add_argument("--truth", required=True, metavar="FIELD", help="ground-truth field")
    compare.add_argument(
        "--ignore",
        type=_code_list,
        default=(),
        metavar="CODES",
        help="codes to leave out, e.g. 0,7",
    )
    compare.set_defaults(run=_run_compare, summary=_summarise_compare)

    generate = commands.add_parser(
        "generate",
        parents=[common],
        help="write a synthetic building scan with ground-truth classes",
        description="Samples a heritage temple or a hall like a terrestrial scan (noise, "
        "outliers, colours) and writes it with the true class of every point in field 'truth'.",
    )
    generate.add_argument(
        "--kind",
        choices=("temple", "hall", "site"),
        default="temple",
        help="a heritage temple, a hall, or a construction site with its design model",
    )
    generate.add_argument(
        "--model",
        metavar="OBJ",
        help="site only: where to write the design model (default OUT_design.obj)",
    )
    generate.add_argument(
        "--displaced",
        type=_non_negative_float,
        default=2.0,
        metavar="M",
        help="site only: how far the material stack stands from its designed place (m)",
    )
    generate.add_argument("--points", type=_positive_int, default=200_000, metavar="N")
    generate.add_argument(
        "--noise", type=_non_negative_float, default=0.005, metavar="SIGMA", help="metres"
    )
    generate.add_argument(
        "--outliers", type=_probability, default=0.01, metavar="F", help="share of outliers"
    )
    generate.add_argument(
        "--origin", type=_origin, metavar="X,Y,Z", help="place it at survey coordinates"
    )
    generate.add_argument(
        "--seed", type=int, default=0, metavar="S", help="random seed (default 0)"
    )
    generate.add_argument("--out", required=True, metavar="OUT", help="output scan file")
    generate.set_defaults(run=_run_generate, summary=_summarise_generate)

    distance = commands.add_parser(
        "distance",
        parents=[common],
        help="distance of a scan to its design model: safety bands and risk objects",
        description="Measures every scan point's distance to the design model (a mesh, an IFC "
        "file or a reference scan; PAPERS.md §3), counts the safe/caution/danger bands and "
        "lists the objects standing off the design, highest risk first.",
    )
    distance.add_argument("scan", metavar="SCAN")
    distance.add_argument("model", metavar="MODEL", help="mesh (obj, stl, ply, gltf), IFC or scan")
    distance.add_argument(
        "--signed", action="store_true", help="signed distances (positive outside the model)"
    )
    distance.add_argument(
        "--max-distance",
        type=_positive_float,
        metavar="M",
        help="search radius against a reference scan (points beyond get inf)",
    )
    distance.add_argument(
        "--thresholds",
        type=_threshold_pair,
        default=(0.1, 0.5),
        metavar="CAUTION,DANGER",
        help="band limits in scene units (default 0.1,0.5)",
    )
    distance.add_argument(
        "--labels", metavar="FIELD", help="label field giving each object its class"
    )
    distance.add_argument(
        "--out", metavar="OUT", help="scan file with fields 'distance' and 'risk_band'"
    )
    distance.add_argument("--objects", metavar="CSV", help="object table as CSV")
    distance.add_argument("--report", metavar="HTML", help="self-contained HTML report")
    distance.set_defaults(run=_run_distance, summary=_summarise_distance)
    return parser


# --- entry point -------------------------------------------------------------------------------
def _fail(message: str, code: int) -> int:
    # One line, whatever the message holds.
    sys.stderr.write(f"{PROG}: error: {' '.join(str(message).split())}\n")
    return code


def _wants_gui(argv: Sequence[str]) -> bool:
    return not argv or (argv[0] not in COMMANDS and not argv[0].startswith("-"))


def _open_gui(paths: list[str], debug: bool) -> int:
    unknown = [p for p in paths[:1] if not Path(p).exists() and not Path(p).suffix]
    if unknown:
        return _fail(
            f"unknown command or missing file '{unknown[0]}' (commands: {', '.join(COMMANDS)})",
            EXIT_USAGE,
        )
    try:
        from app.gui import run_gui
    except ImportError as error:
        if debug:
            traceback.print_exc()
        return _fail(f"cannot start the window: {error}", EXIT_UNEXPECTED)
    try:
        return int(run_gui(paths) or 0)
    except Exception as error:  # noqa: BLE001 - same one-line contract as the commands
        if debug:
            traceback.print_exc()
        return _fail(
            f"unexpected {type(error).__name__} in the window: {error} "
            "(run with --debug for the traceback)",
            EXIT_UNEXPECTED,
        )


def main(argv: Sequence[str] | None = None) -> int:
    """Run BuildScan with command-line arguments ``argv`` (default: ``sys.argv[1:]``).

    Returns the exit status: 0 success, 1 unexpected error, 2 usage or input error.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    without_debug = [arg for arg in argv if arg != "--debug"]
    if _wants_gui(without_debug):
        return _open_gui(without_debug, debug)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    if args.command is None:
        parser.print_help()
        return EXIT_OK

    from processing.errors import BuildScanError

    try:
        result = args.run(args)
        _emit(args, result, args.summary)
        return EXIT_OK
    except (BuildScanError, UsageError) as error:
        if args.debug:
            traceback.print_exc()
        return _fail(str(error), EXIT_USAGE)
    except OSError as error:
        # The readers and writers wrap what they expect; this is the file system saying no.
        if args.debug:
            traceback.print_exc()
        where = f"{error.filename}: " if error.filename else ""
        return _fail(f"{where}{error.strerror or error}", EXIT_USAGE)
    except KeyboardInterrupt:
        return _fail("interrupted.", 130)
    except Exception as error:  # noqa: BLE001 - the last line of defence of a command-line tool
        if args.debug:
            traceback.print_exc()
        return _fail(
            f"unexpected {type(error).__name__}: {error} (run with --debug for the traceback)",
            EXIT_UNEXPECTED,
        )
