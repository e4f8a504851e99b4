"""Tiled processing on the command line: ``import`` into a tile store, and the
``--store`` / ``--workers`` / ``--scheduler`` options of ``preprocess``, ``distance``,
``classify`` and ``denoise``.

::

    buildscan import campaign_*.laz --store site.zarr --tile 50
    buildscan preprocess --store site.zarr --sor 20,2 --workers 2 --out clean.laz
    buildscan distance --store site.zarr design.obj --scheduler tcp://host:8786 --out dist.laz

A tiled run gives the same points as the untiled one (docs/tiling.md: distributed
part; see :mod:`processing.tiled.parallel`). A tile that fails twice fails the command
(exit 2, the failed tiles named) and nothing is written, unless ``--partial``
asks for the other tiles: then the failed ones are listed in ``failed_tiles``
and in a warning.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path
from typing import Any

from app.cli.arguments import (
    UsageError,
    default_text,
    params_from_args,
    positive_float,
    positive_int,
)
from app.cli.params import (
    denoise_params,
    distance_params,
    import_params,
    inference_params,
    object_params,
    plane_params,
    risk_thresholds,
    segment_settings,
)
from app.cli.steps import (
    check_folder,
    check_output,
    cluster_rows,
    read_reference,
    register_inputs,
    write_cluster_csv,
)
from processing.fields import DISTANCE_FIELD, NEAREST_ELEMENT_FIELD, RISK_BAND_FIELD
from processing.tiled.store import ImportParams


def add_tiled_options(parser: argparse.ArgumentParser, *, store_flag: str | None = None) -> None:
    """``--store`` / ``--workers`` / ``--scheduler`` / ``--tile`` on an existing subcommand.

    ``store_flag``: for commands whose positional arguments are the stores themselves,
    ``--store`` is a flag with this help text instead of taking a folder.
    """
    group = parser.add_argument_group("tiled processing (Dask)")
    if store_flag is None:
        group.add_argument(
            "--store", metavar="DIR", help="tile store made by 'import', in place of the scan file"
        )
    else:
        group.add_argument("--store", action="store_true", help=store_flag)
    where = group.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=positive_int, metavar="N", help="run tiled on N local worker processes"
    )
    where.add_argument(
        "--scheduler", metavar="ADDRESS", help="run tiled on a Dask scheduler (tcp://host:8786)"
    )
    group.add_argument(
        "--tile",
        type=positive_float,
        metavar="SIZE",
        help="tile edge when a scan file is tiled on the fly "
        f"({default_text(ImportParams, 'tile_size')})",
    )
    group.add_argument(
        "--partial",
        action="store_true",
        help="write the output even if some tiles fail (they are left out and listed); "
        "by default a failed tile fails the command and nothing is written",
    )


def wants_tiled(args: argparse.Namespace) -> bool:
    return any(getattr(args, name, None) is not None for name in ("store", "workers", "scheduler"))


def is_store_path(path: str | None) -> bool:
    """A folder argument in place of a scan file is a tile store."""
    return path is not None and Path(path).is_dir()


def add_import_parser(commands, common: argparse.ArgumentParser) -> None:
    parser = commands.add_parser(
        "import",
        parents=[common],
        help="import LAS/LAZ/E57 files into a tile store for tiled processing",
        description="Streams the files chunk by chunk into a Zarr tile store (XY tiles with a "
        "spatial index), so campaigns larger than memory can be processed tile by tile.",
    )
    parser.add_argument("files", nargs="+", metavar="FILE", help="LAS, LAZ or E57 files")
    parser.add_argument("--store", required=True, metavar="DIR", help="the store to create")
    parser.add_argument(
        "--tile",
        type=positive_float,
        metavar="SIZE",
        help=f"tile edge in scene units ({default_text(ImportParams, 'tile_size')})",
    )
    parser.add_argument(
        "--chunk",
        type=positive_int,
        metavar="N",
        help="points decoded at a time "
        f"(bounds the memory; {default_text(ImportParams, 'chunk_points')})",
    )
    parser.set_defaults(run=run_import, summary=summarise_import)


def add_tiles_parser(commands, common: argparse.ArgumentParser) -> None:
    """``tiles lod STORE``: check or rebuild a tile store's level of detail."""
    parser = commands.add_parser(
        "tiles",
        help="maintain a tile store (its level of detail)",
        description="Maintenance of a tile store made by 'import'.",
    )
    actions = parser.add_subparsers(dest="tiles_action", metavar="ACTION", required=True)
    lod = actions.add_parser(
        "lod",
        parents=[common],
        help="check the store's level of detail and rebuild it if missing or damaged",
        description="A store keeps every tile in level-of-detail order with the levels in its "
        "index, so the window streams it without holding it. Stores written before that, or "
        "with a damaged index entry, are rewritten tile by tile (each tile swapped in whole).",
    )
    lod.add_argument("store", metavar="STORE", help="the tile store folder")
    what = lod.add_mutually_exclusive_group()
    what.add_argument(
        "--check",
        action="store_true",
        help="only check: exit 2 with the problem if the level of detail is missing or damaged",
    )
    what.add_argument(
        "--force", action="store_true", help="rebuild even if the level of detail is usable"
    )
    lod.set_defaults(run=run_tiles_lod, summary=summarise_tiles_lod)


def run_tiles_lod(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from processing.errors import ProjectError
    from processing.tiled.store import TileStore
    from processing.tiled.store_lod import StoreLodSource, lod_problem, rebuild_lod

    if not Path(args.store).is_dir():
        raise UsageError(f"{args.store} is not a tile store folder.")
    started = time.perf_counter()
    store = TileStore.open(args.store)
    problem = lod_problem(store)
    if args.check and problem is not None:
        raise ProjectError(problem)
    rebuilt = not args.check and (problem is not None or args.force)
    if rebuilt:
        store = rebuild_lod(store)
    source = StoreLodSource(store)
    # Each tile's level 0 is a root: nodes per root = levels per tile.
    roots = source.nodes.parent == -1
    per_tile = np.bincount(np.cumsum(roots) - 1) if roots.size else np.zeros(0, np.int64)
    return {
        "store": str(store.path),
        "points": store.n_points,
        "tiles": len(store.tiles),
        "nodes": len(source.nodes),
        "levels": {
            "min": int(per_tile.min()) if per_tile.size else 0,
            "max": int(per_tile.max()) if per_tile.size else 0,
        },
        "problem": problem,
        "rebuilt": rebuilt,
        "seconds": time.perf_counter() - started,
    }


def summarise_tiles_lod(result: dict[str, Any]) -> str:
    state = (
        f"rebuilt ({result['problem'] or 'forced'})"
        if result["rebuilt"]
        else "usable, nothing to do"
    )
    return (
        f"{result['store']}: level of detail {state}; {result['points']:,} points in "
        f"{result['tiles']} tiles, {result['levels']['min']}-{result['levels']['max']} "
        f"levels a tile ({result['seconds']:.2f} s)"
    )


def _check_store_target(path: str) -> Path:
    from processing.atomic import check_output_path
    from processing.errors import ScanWriteError

    target = Path(path)
    if not target.parent.is_dir():
        raise ScanWriteError(target, f"the folder {target.parent} does not exist.")
    check_output_path(target)
    if target.exists() and not target.is_dir():
        raise ScanWriteError(target, "this is a file, not a store folder; choose another name.")
    return target


def run_import(args: argparse.Namespace) -> dict[str, Any]:
    from processing.tiled.store import import_scans

    params = import_params(args)
    register_inputs(*args.files)
    target = _check_store_target(args.store)
    result = import_scans(args.files, target, params)
    store = result.store
    lo, hi = store.global_bounds()
    return {
        "files": [str(Path(f)) for f in args.files],
        "store": str(target),
        "points": result.n_points,
        "tiles": result.n_tiles,
        "tile_size": params.tile_size,
        "grid": list(store.grid.shape),
        "bounds": {"min": lo, "max": hi},
        "shift": store.shift,
        "fields": store.field_names,
        "seconds": result.seconds,
    }


def summarise_import(result: dict[str, Any]) -> str:
    return (
        f"imported {result['points']:,} points from {len(result['files'])} file(s) into "
        f"{result['tiles']} tiles of {result['tile_size']:g} ({result['grid'][0]} x "
        f"{result['grid'][1]} grid) in {result['store']} ({result['seconds']:.2f} s)"
    )


# --- running tiled ----------------------------------------------------------------------------
def cluster_spec(args: argparse.Namespace):
    """The cluster of ``--scheduler`` / ``--workers`` (2 local workers by default)."""
    from processing.tiled.parallel import ClusterSpec

    # quiet: a failed tile is reported once, by the command, not as worker tracebacks.
    if args.scheduler is not None:
        return ClusterSpec(scheduler=args.scheduler, quiet=True)
    return ClusterSpec(workers=args.workers or 2, quiet=True)


def _given_store(args: argparse.Namespace, file_arg: str):
    """The ``--store`` opened (its index checked), or None for a scan file to tile."""
    from processing.tiled.store import TileStore

    path = getattr(args, file_arg)
    if args.store is not None and path is not None:
        raise UsageError(f"give either a scan file ({path}) or --store, not both.")
    if args.store is not None:
        return TileStore.open(args.store)
    if path is None:
        raise UsageError("give a scan file or --store DIR.")
    return None


@contextlib.contextmanager
def _input_store(args: argparse.Namespace, file_arg: str, given):
    """The store to process: ``given``, or the scan file tiled into a temporary one."""
    from processing.tiled.store import import_scans

    if given is not None:
        yield given, 0.0
        return
    params = params_from_args(ImportParams, args, {"tile_size": "tile"})
    with tempfile.TemporaryDirectory(prefix="buildscan-tiles-") as folder:
        start = time.perf_counter()
        imported = import_scans([getattr(args, file_arg)], Path(folder) / "store", params)
        yield imported.store, time.perf_counter() - start


@contextlib.contextmanager
def tiled_run(args: argparse.Namespace, file_arg: str):
    """(store, import seconds, scratch folder, cluster, cluster info) of one tiled command.

    What can fail for the user's reasons comes first: a wrong scheduler address
    fails in seconds, before a scan file is tiled, and an unreadable or untileable
    scan file fails before a local cluster spends its start-up time.
    """
    from processing.tiled.parallel import TileCluster

    spec = cluster_spec(args)  # a malformed address or worker count fails here, at once
    given = _given_store(args, file_arg)
    with contextlib.ExitStack() as stack:
        if spec.scheduler is not None:
            cluster = stack.enter_context(TileCluster(spec))
        store, import_seconds = stack.enter_context(_input_store(args, file_arg, given))
        if spec.scheduler is None:
            cluster = stack.enter_context(TileCluster(spec))
        scratch = stack.enter_context(tempfile.TemporaryDirectory(prefix="buildscan-out-"))
        yield store, import_seconds, Path(scratch), cluster, cluster.describe()


def check_tiles(args: argparse.Namespace, failed: dict, n_tiles: int, operation: str) -> None:
    """Refuse an incomplete result unless ``--partial``; then warn in the output.

    Called before anything is written, so a refused run leaves no file.
    """
    from processing.tiled.parallel import TileFailureError, failed_tiles_message, require_all_tiles

    if not failed:
        return
    if not args.partial:
        try:
            require_all_tiles(failed, n_tiles, operation)
        except TileFailureError as error:
            raise TileFailureError(f"{error} --partial writes the other tiles.") from None
    warning = f"{failed_tiles_message(failed, n_tiles)}; their points are missing from the output."
    args.tile_warning = warning
    summary = args.summary
    if not getattr(summary, "warns", False):

        def warned(result: dict[str, Any]) -> str:
            return summary(result).rstrip("\n") + f"\nwarning: {result['warning']}"

        warned.warns = True
        args.summary = warned


def with_tile_warning(args: argparse.Namespace, result: dict[str, Any]) -> dict[str, Any]:
    """``result`` with the ``warning`` :func:`check_tiles` recorded for a ``--partial`` run."""
    warning = getattr(args, "tile_warning", None)
    if warning is not None:
        result["warning"] = warning
    return result


def cluster_figures(n_tiles: int, failed: dict, cluster_info, import_seconds: float) -> dict:
    """The figures every tiled command reports: tiles, failed tiles, cluster, import time."""
    return {
        "tiles": n_tiles,
        "failed_tiles": failed,
        "cluster": cluster_info.status_text(),
        "workers": cluster_info.workers,
        "read_seconds": import_seconds,
    }


def write_store(store, out: str) -> Path:
    """LAS/LAZ streamed tile by tile; other formats need the whole cloud in memory."""
    from processing.tiled.store import export_las

    target = Path(out)
    if target.name.lower().endswith(".copc.laz"):
        from processing.io.copc import write_copc

        return write_copc(store, target)  # streamed tile by tile too
    if target.suffix.lower() in (".las", ".laz"):
        return export_las(store, target)
    from processing.io import write_scan

    return write_scan(store.read_all(), target)


def run_preprocess_tiled(args: argparse.Namespace) -> dict[str, Any]:
    from processing.preprocess import OutlierParams, SmoothingParams, VoxelParams
    from processing.tiled.parallel import preprocess_store

    voxel = VoxelParams(args.voxel) if args.voxel is not None else None
    sor = OutlierParams(k=args.sor[0], alpha=args.sor[1]) if args.sor is not None else None
    smooth = SmoothingParams(sigma=args.smooth) if args.smooth is not None else None
    check_output(args.out)
    total_start = time.perf_counter()
    with tiled_run(args, "file") as (store, import_seconds, scratch, cluster, cluster_info):
        output = preprocess_store(
            cluster, store, Path(scratch) / "out", voxel=voxel, sor=sor, smooth=smooth
        )
        check_tiles(args, output.failed, len(store.tile_ids), "Preprocessing")
        start = time.perf_counter()
        out = write_store(output.store, args.out)
        write_seconds = time.perf_counter() - start
        n_tiles = len(store.tile_ids)
    result = {
        "file": str(Path(args.file or args.store)),
        "store": args.store,
        "points_in": output.points_in,
        "points_out": output.points_out,
        "steps": output.steps,
        **cluster_figures(n_tiles, output.failed, cluster_info, import_seconds),
        "process_seconds": output.seconds,
        "write_seconds": write_seconds,
        "seconds": time.perf_counter() - total_start,
        "out": str(out),
    }
    return with_tile_warning(args, result)


def run_distance_tiled(args: argparse.Namespace) -> dict[str, Any]:
    from processing.models import DesignModel
    from processing.tiled.parallel import distance_store
    from processing.tiled.risk import risk_objects_store

    thresholds = risk_thresholds(args)
    params = distance_params(args)
    if args.out is not None:
        check_output(args.out)
    if args.report is not None:
        raise UsageError(
            "--report needs the untiled run (its plan views draw every point); "
            "--objects writes the object table of a tiled run."
        )
    if args.objects is not None:
        check_folder(args.objects)
    total_start = time.perf_counter()
    with tiled_run(args, "scan") as (store, import_seconds, scratch, cluster, cluster_info):
        if args.labels is not None and args.labels not in store.fields:
            raise UsageError(f"the store has no field '{args.labels}'.")
        reference = read_reference(args.model, store.shift)
        tiled = distance_store(cluster, store, reference, params, Path(scratch) / "out")
        n_tiles = len(store.tile_ids)
        if not args.partial:
            # Objects from part of the scan would be wrong: stop before grouping them.
            check_tiles(args, tiled.failed, n_tiles, "The distance map")
        result_store = tiled.store
        n_points = result_store.n_points
        # Objects are global: the tiles send their points off the design, grouped here.
        model = reference if isinstance(reference, DesignModel) else None
        analysis = risk_objects_store(
            cluster,
            result_store,
            thresholds,
            object_params(args, thresholds),
            model=model,
        )
        failed = {**tiled.failed, **analysis.summary.get("failed_tiles", {})}
        check_tiles(args, failed, n_tiles, "The distance map")
        bands = analysis.bands
        objects = [item.to_row() for item in analysis.objects]
        objects_csv = None
        if args.objects is not None:
            from processing.report import write_objects_csv

            objects_csv = write_objects_csv(analysis, args.objects)
        out = None
        if args.out is not None:
            out = write_store(_with_bands(result_store, thresholds, scratch), args.out)
    result: dict[str, Any] = {
        "scan": str(Path(args.scan or args.store)),
        "store": args.store,
        "model": str(Path(args.model)),
    }
    result.update(tiled.summary)
    result.update(
        {
            "signed": tiled.signed,
            "points": n_points,
            "thresholds": {"caution": thresholds.caution, "danger": thresholds.danger},
            "bands": bands,
            "objects": objects,
            **cluster_figures(n_tiles, failed, cluster_info, import_seconds),
            "distance_seconds": tiled.seconds,
            "seconds": time.perf_counter() - total_start,
        }
    )
    if out is not None:
        result["out"] = str(out)
    if objects_csv is not None:
        result["objects_csv"] = str(objects_csv)
    return with_tile_warning(args, result)


def _with_bands(store, thresholds, scratch: str):
    """The distance store with 'risk_band' added and 'nearest_element' dropped, tile by tile."""
    from processing.risk import classify_bands
    from processing.tiled.store import StoreWriter

    writer = StoreWriter.create(Path(scratch) / "bands")
    written = {}
    for tid in store.tile_ids:
        cloud = store.read_tile(tid)
        bands = classify_bands(cloud.fields[DISTANCE_FIELD], thresholds)
        cloud = cloud.without_field(NEAREST_ELEMENT_FIELD).with_field(RISK_BAND_FIELD, bands)
        written[tid] = writer.write_tile(tid, cloud, store.point_ids(tid))
    return writer.finish(written, store, store.name)


def run_classify_tiled(args: argparse.Namespace) -> dict[str, Any]:
    from processing.semantic.checkpoint import load_checkpoint, shipped_weights
    from processing.tiled.semantic import classify_store

    if args.out is not None:
        check_output(args.out)
    if args.weights is None and args.model == "pointnet2":
        raise UsageError("there is no shipped PointNet++; give its checkpoint with --weights.")
    weights = Path(args.weights) if args.weights else shipped_weights(args.kind)
    model = load_checkpoint(weights)
    if args.model is not None and model.architecture != args.model:
        raise UsageError(f"{weights} holds a {model.architecture} model, not {args.model}.")
    # One torch thread per worker: the workers are the parallelism.
    params = inference_params(args, threads=1)
    total_start = time.perf_counter()
    with tiled_run(args, "scan") as (store, import_seconds, scratch, cluster, cluster_info):
        tiled = classify_store(
            cluster, store, model, Path(scratch) / "out", params, label_field=args.field
        )
        check_tiles(args, tiled.failed, len(store.tile_ids), "Classification")
        out = write_store(tiled.store, args.out) if args.out is not None else None
        n_tiles = len(store.tile_ids)
    points = int(sum(tiled.counts.values()))
    result: dict[str, Any] = {
        "scan": str(Path(args.scan or args.store)),
        "store": args.store,
        "weights": str(weights),
        "architecture": model.architecture,
        "field": args.field,
        "points": points,
        "classes": tiled.statistics,
        "halo": tiled.halo,
        "crops": None,
        "missing_features": [],
        **cluster_figures(n_tiles, tiled.failed, cluster_info, import_seconds),
        "classify_seconds": tiled.seconds,
        "points_per_second": points / max(tiled.seconds, 1e-9),
        "seconds": time.perf_counter() - total_start,
    }
    if out is not None:
        result["out"] = str(out)
    return with_tile_warning(args, result)


def run_denoise_tiled(args: argparse.Namespace) -> dict[str, Any]:
    from processing.tiled.denoise import denoise_store

    params = denoise_params(args)
    if params.method == "threshold":
        raise UsageError("--method threshold is per point: run it without tiles.")
    check_output(args.out)
    if args.report is not None:
        check_folder(args.report)
    total_start = time.perf_counter()
    with tiled_run(args, "file") as (store, import_seconds, scratch, cluster, cluster_info):
        tiled = denoise_store(
            cluster, store, Path(scratch) / "out", params,
            sample_points=args.sample, drop=args.drop, seed=args.seed,
        )  # fmt: skip
        check_tiles(args, tiled.failed, len(store.tile_ids), "Denoising")
        start = time.perf_counter()
        out = write_store(tiled.store, args.out)
        write_seconds = time.perf_counter() - start
        n_tiles = len(store.tile_ids)
    model = tiled.model
    rows = cluster_rows(model.clusters, tiled.dropped)
    for row in rows:
        # The model's table counts the sample; the run counts every point.
        row["count"] = tiled.counts.get(row["cluster"], 0)
        row["share"] = row["count"] / max(tiled.points_in, 1)
    output: dict[str, Any] = {
        "file": str(Path(args.file or args.store)),
        "store": args.store,
        "points": tiled.points_in,
        "sample_points": tiled.sample_points,
        "method": model.method,
        "features": list(model.features.names),
        "clusters": rows,
        "metrics": None if model.metrics is None else model.metrics.as_dict(),
        "suggested_drop": list(model.suggested_drop),
        "dropped_clusters": sorted(tiled.dropped),
        "kept": tiled.points_out,
        "dropped": tiled.points_in - tiled.points_out,
        "out": str(out),
        **cluster_figures(n_tiles, tiled.failed, cluster_info, import_seconds),
        "write_seconds": write_seconds,
        "timings": dict(tiled.seconds),
    }
    if args.report is not None:
        output["report"] = write_cluster_csv(rows, model.features.names, args.report)
    output["seconds"] = time.perf_counter() - total_start
    return with_tile_warning(args, output)


def run_planes_tiled(args: argparse.Namespace) -> dict[str, Any]:
    """RANSAC planes of a store from a sample, then ``plane_id`` for every point (Dask)."""
    from processing.tiled.store_global import planes_store

    if args.heights is not None:
        raise UsageError(
            "--heights needs the untiled run (height bands come from the whole building); "
            "the tiled run writes plane_id."
        )

    # The tiled run has no height bands: only a given --min-width turns the sliver guard on.
    fixed = {} if args.min_width is None else {"min_width": args.min_width}
    settings = segment_settings(args)
    plane_params(args, **fixed)
    check_output(args.out)
    total_start = time.perf_counter()
    with tiled_run(args, "file") as (store, import_seconds, scratch, cluster, cluster_info):
        distance, source = args.distance, "given"
        if distance is None:
            from processing.thresholds import suggest_thresholds

            sample = store.sample(min(args.sample, 500_000), rng=args.seed, fields=[])
            suggestion = suggest_thresholds(
                sample.points,
                rng=args.seed,
                units_per_metre=settings.units_per_metre,
                ground_model=settings.ground_model,
            )
            distance, source = float(suggestion.distance_threshold), "suggested"
        params = plane_params(args, **fixed, distance_threshold=distance)
        tiled = planes_store(
            cluster, store, Path(scratch) / "out", params, sample_points=args.sample, rng=args.seed
        )
        check_tiles(args, tiled.failed, len(store.tile_ids), "The plane labelling")
        out = write_store(tiled.store, args.out)
        n_tiles = len(store.tile_ids)
    result = tiled.to_dict()
    result.update(
        {
            "file": str(Path(args.file or args.store)),
            "store": args.store,
            "points": int(sum(tiled.counts.values())),
            "distance": distance,
            "distance_source": source,
            **cluster_figures(n_tiles, tiled.failed, cluster_info, import_seconds),
            "seconds": time.perf_counter() - total_start,
            "out": str(out),
        }
    )
    return with_tile_warning(args, result)
