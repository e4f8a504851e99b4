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
import contextlib
import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from app.cli.arguments import (
    OneLineParser,
    UsageError,
    code_list,
    default_of,
    default_text,
    height_list,
    non_negative_float,
    origin,
    positive_float,
    positive_int,
    probability,
    sor_pair,
    threshold_pair,
)
from app.cli.bench_registration_command import add_bench_registration_parser
from app.cli.constants import COMMANDS, EXIT_OK, EXIT_UNEXPECTED, EXIT_USAGE, PROG
from app.cli.curtainwall_command import add_curtainwall_parser
from app.cli.denoise_command import add_denoise_parser, add_quality_parser
from app.cli.distance_command import run_distance, summarise_distance
from app.cli.monitoring_command import add_monitoring_parsers
from app.cli.output import emit_result
from app.cli.planes_command import run_planes, summarise_planes
from app.cli.register_command import add_register_parser
from app.cli.scan_commands import (
    run_compare,
    run_generate,
    run_info,
    run_preprocess,
    summarise_compare,
    summarise_generate,
    summarise_info,
    summarise_preprocess,
)
from app.cli.scenes_command import add_scenes_parser
from app.cli.semantic_command import add_semantic_parser
from app.cli.tiles_command import add_import_parser, add_tiled_options, add_tiles_parser
from app.parameters import SegmentSettings
from processing.building import BuildingParams
from processing.fields import (
    BUILDING_CLASS_FIELD,
    DISTANCE_FIELD,
    PLANE_ID_FIELD,
    RISK_BAND_FIELD,
    TRUTH_FIELD,
)
from processing.ransac import PlaneParams
from processing.risk import RiskThresholds
from processing.units import UNITS_PER_METRE

__all__ = ["COMMANDS", "build_parser", "main"]


# --- parser ----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the subcommands (the GUI form is handled before it)."""
    parser = OneLineParser(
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
        dest="command", metavar="COMMAND", parser_class=OneLineParser, prog=PROG
    )

    info = commands.add_parser(
        "info", parents=[common], help="points, bounds, fields and classes of a scan"
    )
    info.add_argument("file", metavar="FILE")
    info.set_defaults(run=run_info, summary=summarise_info)

    pre = commands.add_parser(
        "preprocess",
        parents=[common],
        help="voxel downsampling -> outlier removal -> Gaussian smoothing",
        description="Runs the steps given, in the order voxel -> SOR -> smooth "
        "(method: docs/preprocessing.md).",
    )
    pre.add_argument("file", metavar="FILE", nargs="?", help="scan file (or --store DIR)")
    pre.add_argument("--voxel", type=positive_float, metavar="V", help="voxel edge (scene units)")
    pre.add_argument(
        "--sor",
        type=sor_pair,
        metavar="K,ALPHA",
        help="statistical outlier removal: K neighbours, ALPHA standard deviations (e.g. 20,2)",
    )
    pre.add_argument(
        "--smooth", type=positive_float, metavar="SIGMA", help="Gaussian smoothing sigma"
    )
    pre.add_argument("--out", required=True, metavar="OUT", help="output scan file")
    add_tiled_options(pre)
    pre.set_defaults(run=run_preprocess, summary=summarise_preprocess)

    planes = commands.add_parser(
        "planes",
        parents=[common],
        help="RANSAC planes and height bands: building classes",
        description="Segments the building into planes and height bands "
        "(method: docs/planes-ransac.md) and "
        f"writes the classes as field '{BUILDING_CLASS_FIELD}' (LAS/LAZ: classification) and "
        f"'{PLANE_ID_FIELD}'. Omitted --distance/--heights are suggested from the data.",
    )
    planes.add_argument("file", metavar="FILE", nargs="?", help="scan file (or --store DIR)")
    planes.add_argument(
        "--distance",
        type=positive_float,
        metavar="D",
        help="RANSAC distance threshold (scene units; default: suggested from the data)",
    )
    planes.add_argument(
        "--heights",
        type=height_list,
        metavar="H1,H2,...",
        help="height thresholds above the ground plane ('none' for no bands)",
    )
    planes.add_argument(
        "--min-inliers",
        type=positive_int,
        metavar="M",
        help=f"smallest plane ({default_text(PlaneParams, 'min_inliers')}; "
        "method: docs/planes-ransac.md)",
    )
    planes.add_argument(
        "--max-planes",
        type=positive_int,
        metavar="N",
        help=f"most planes extracted ({default_text(PlaneParams, 'max_planes')})",
    )
    planes.add_argument(
        "--confidence",
        type=probability,
        metavar="P",
        help=f"RANSAC confidence ({default_text(PlaneParams, 'confidence')}; "
        "method: docs/planes-ransac.md)",
    )
    planes.add_argument(
        "--max-iterations",
        type=positive_int,
        metavar="K",
        help=f"most RANSAC trials per plane ({default_text(PlaneParams, 'max_iterations')}, "
        "method: docs/planes-ransac.md)",
    )
    planes.add_argument(
        "--min-width",
        type=non_negative_float,
        metavar="W",
        help="ignore plane parts narrower than W (scene units; default "
        f"{default_of(BuildingParams, 'min_plane_width'):g} m in --units, 0 = classic RANSAC)",
    )
    planes.add_argument(
        "--ground",
        choices=("plane", "terrain"),
        help="heights above the floor plane (buildings, TLS) or above a terrain surface "
        f"(airborne or sloping sites); {default_text(BuildingParams, 'ground_model')}",
    )
    planes.add_argument(
        "--units",
        choices=tuple(UNITS_PER_METRE),
        help="scene units, for the metre-based defaults "
        f"({default_text(SegmentSettings, 'units')}; us-ft for US survey feet)",
    )
    planes.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    planes.add_argument(
        "--suggest", action="store_true", help="report thresholds suggested from the data"
    )
    planes.add_argument("--out", required=True, metavar="OUT", help="output scan file")
    planes.add_argument(
        "--sample",
        type=positive_int,
        default=2_000_000,
        metavar="N",
        help="tiled runs: RANSAC runs on a uniform sample of N points, then every point of "
        "every tile gets its plane (default 2000000)",
    )
    add_tiled_options(planes)
    planes.set_defaults(run=run_planes, summary=summarise_planes)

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
        type=code_list,
        default=(),
        metavar="CODES",
        help="codes to leave out, e.g. 0,7",
    )
    compare.set_defaults(run=run_compare, summary=summarise_compare)

    generate = commands.add_parser(
        "generate",
        parents=[common],
        help="write a synthetic building scan with ground-truth classes",
        description="Samples a heritage temple or a hall like a terrestrial scan (noise, "
        "outliers, colours) and writes it with the true class of every point in field "
        f"'{TRUTH_FIELD}'.",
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
        type=non_negative_float,
        default=2.0,
        metavar="M",
        help="site only: how far the material stack stands from its designed place (m)",
    )
    generate.add_argument("--points", type=positive_int, default=200_000, metavar="N")
    generate.add_argument(
        "--noise", type=non_negative_float, default=0.005, metavar="SIGMA", help="metres"
    )
    generate.add_argument(
        "--outliers", type=probability, default=0.01, metavar="F", help="share of outliers"
    )
    generate.add_argument(
        "--origin", type=origin, metavar="X,Y,Z", help="place it at survey coordinates"
    )
    generate.add_argument(
        "--seed", type=int, default=0, metavar="S", help="random seed (default 0)"
    )
    generate.add_argument("--out", required=True, metavar="OUT", help="output scan file")
    generate.set_defaults(run=run_generate, summary=summarise_generate)

    distance = commands.add_parser(
        "distance",
        parents=[common],
        help="distance of a scan to its design model: safety bands and risk objects",
        description="Measures every scan point's distance to the design model (a mesh, an IFC "
        "file or a reference scan; method: docs/risk-map.md), counts the safe/caution/danger "
        "bands and "
        "lists the objects standing off the design, highest risk first.",
    )
    distance.add_argument("scan", metavar="SCAN", nargs="?", help="scan file (or --store DIR)")
    distance.add_argument("model", metavar="MODEL", help="mesh (obj, stl, ply, gltf), IFC or scan")
    distance.add_argument(
        "--signed", action="store_true", help="signed distances (positive outside the model)"
    )
    distance.add_argument(
        "--max-distance",
        type=positive_float,
        metavar="M",
        help="search radius against a reference scan (points beyond get inf)",
    )
    distance.add_argument(
        "--thresholds",
        type=threshold_pair,
        metavar="CAUTION,DANGER",
        help="band limits in scene units (default "
        f"{default_of(RiskThresholds, 'caution'):g},{default_of(RiskThresholds, 'danger'):g})",
    )
    distance.add_argument(
        "--labels", metavar="FIELD", help="label field giving each object its class"
    )
    distance.add_argument(
        "--out",
        metavar="OUT",
        help=f"scan file with fields '{DISTANCE_FIELD}' and '{RISK_BAND_FIELD}'",
    )
    distance.add_argument("--objects", metavar="CSV", help="object table as CSV")
    distance.add_argument("--report", metavar="HTML", help="self-contained HTML report")
    add_tiled_options(distance)
    distance.set_defaults(run=run_distance, summary=summarise_distance)
    add_bench_registration_parser(commands, common)
    add_register_parser(commands, common)
    add_curtainwall_parser(commands, common)
    add_denoise_parser(commands, common)
    add_quality_parser(commands, common)
    add_import_parser(commands, common)
    add_tiles_parser(commands, common)
    add_scenes_parser(commands, common)
    add_semantic_parser(commands, common)
    add_monitoring_parsers(commands, common)
    return parser


# --- entry point -------------------------------------------------------------------------------
def _fail(message: str, code: int) -> int:
    # One line, whatever the message holds.
    sys.stderr.write(f"{PROG}: error: {' '.join(str(message).split())}\n")
    return code


#: Opens the window on the given files and returns the exit status.
WindowOpener = Callable[[list[str]], int]


def _wants_gui(argv: Sequence[str]) -> bool:
    return not argv or (argv[0] not in COMMANDS and not argv[0].startswith("-"))


def _open_gui(paths: list[str], debug: bool, open_window: WindowOpener | None) -> int:
    unknown = [p for p in paths[:1] if not Path(p).exists() and not Path(p).suffix]
    if unknown:
        return _fail(
            f"unknown command or missing file '{unknown[0]}' (commands: {', '.join(COMMANDS)})",
            EXIT_USAGE,
        )
    if open_window is None:
        return _fail(
            f"no command given (commands: {', '.join(COMMANDS)}); "
            "`python main.py [FILE ...]` opens the window",
            EXIT_USAGE,
        )
    try:
        return int(open_window(paths) or 0)
    except ImportError as error:
        if debug:
            traceback.print_exc()
        return _fail(f"cannot start the window: {error}", EXIT_UNEXPECTED)
    except Exception as error:  # noqa: BLE001 - same one-line contract as the commands
        if debug:
            traceback.print_exc()
        return _fail(
            f"unexpected {type(error).__name__} in the window: {error} "
            "(run with --debug for the traceback)",
            EXIT_UNEXPECTED,
        )


#: Exit status and message when SIGINT (Ctrl-C) or SIGTERM stops a command: 128 + signal.
_STOPPED = {
    signal.SIGINT: (128 + signal.SIGINT, "interrupted."),
    signal.SIGTERM: (128 + signal.SIGTERM, "terminated."),
}


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[list[int]]:
    """While the block runs, SIGINT and SIGTERM unwind it like Ctrl-C; yields the signals seen.

    Unwinding by KeyboardInterrupt lets every atomic output remove its temporary
    file. The signal is recorded before it is raised, so a writer library that
    turns the interruption into its own error (lazrs reports an I/O error) still
    ends the command as interrupted, not as a failed write.
    """
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received  # handlers can only be installed from the main thread
        return

    def stop(signum, _frame) -> None:
        received.append(signum)
        raise KeyboardInterrupt

    previous = {}
    for signum in _STOPPED:
        with contextlib.suppress(ValueError, OSError):
            previous[signum] = signal.signal(signum, stop)
    try:
        yield received
    finally:
        for signum, handler in previous.items():
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(signum, handler)


def _exit_at_once_on_signals() -> None:
    """After the command: SIGINT/SIGTERM end the process with 130/143 and one line.

    The command's outputs are complete by now (each was renamed into place), so
    nothing needs unwinding; a signal during the interpreter's shutdown would
    otherwise kill it by the signal itself, or print a KeyboardInterrupt traceback.
    """

    def leave(signum, _frame) -> None:
        code, message = _STOPPED[signum]
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        with contextlib.suppress(OSError):
            os.write(2, f"{PROG}: error: {message}\n".encode())
        os._exit(code)

    if threading.current_thread() is threading.main_thread():
        for signum in _STOPPED:
            with contextlib.suppress(ValueError, OSError):
                signal.signal(signum, leave)


def _stopped(received: list[int]) -> int:
    code, message = _STOPPED.get(received[0], _STOPPED[signal.SIGINT])
    return _fail(message, code)


def main(argv: Sequence[str] | None = None, *, open_window: WindowOpener | None = None) -> int:
    """Run BuildScan with command-line arguments ``argv`` (default: ``sys.argv[1:]``).

    Without a command, ``open_window(paths)`` opens the window: the entry point (main.py)
    passes it, so the command line itself never imports Qt.

    Returns the exit status: 0 success, 1 unexpected error, 2 usage or input error,
    130 interrupted (SIGINT), 143 terminated (SIGTERM).
    """
    own_process = argv is None  # the process's entry point, not a test calling in
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    without_debug = [arg for arg in argv if arg != "--debug"]
    if _wants_gui(without_debug):
        return _open_gui(without_debug, debug, open_window)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    if args.command is None:
        parser.print_help()
        return EXIT_OK

    if own_process:
        # Outside the command's own handlers (which restore these when it ends).
        _exit_at_once_on_signals()
    return _run_command(args)


def _run_command(args: argparse.Namespace) -> int:
    """Run the parsed command under the signal handlers and its own input scope."""
    from processing.atomic import input_scope

    with _stop_on_signals() as received:
        try:
            # The files this command reads are its own: no output may replace one of them.
            with input_scope():
                result = args.run(args)
                emit_result(args, result, args.summary)
        except BaseException as error:
            if received:
                # Whatever the signal became on its way out (an I/O error of the writer).
                return _stopped(received)
            return _command_failed(error, args.debug)
        if received:
            return _stopped(received)
        return EXIT_OK


def _command_failed(error: BaseException, debug: bool) -> int:
    """The exit status and one stderr line for a command that raised ``error``."""
    from processing.errors import BuildScanError

    if isinstance(error, KeyboardInterrupt):
        return _fail("interrupted.", 128 + signal.SIGINT)
    if not isinstance(error, Exception):
        raise error  # SystemExit and the like keep their meaning
    if debug:
        traceback.print_exc()
    if isinstance(error, (BuildScanError, UsageError)):
        return _fail(str(error), EXIT_USAGE)
    if isinstance(error, OSError):
        # The readers and writers wrap what they expect; this is the file system saying no.
        where = f"{error.filename}: " if error.filename else ""
        return _fail(f"{where}{error.strerror or error}", EXIT_USAGE)
    # The last line of defence of a command-line tool.
    return _fail(
        f"unexpected {type(error).__name__}: {error} (run with --debug for the traceback)",
        EXIT_UNEXPECTED,
    )
