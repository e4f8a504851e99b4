"""The full fuzz campaign over BuildScan's command line and core (slow; not run in CI).

Each case is one subprocess run of ``python main.py ...`` (or, for projects, a tiny
``python -c`` driver calling ``processing.project.load_project`` and the window's
session restore) on inputs built in a temporary folder by BuildScan's own commands
and functions, then damaged. Areas:

``readers``    every reader (PLY ascii/binary, PCD ascii/binary/binary_compressed, LAS,
               LAZ, XYZ, CSV, NPY, NPZ, E57) with truncations, bit flips, header-field
               bombs (huge and negative counts, sizes, offsets), NaN/inf, wrong extensions,
               a deflate bomb; through ``info`` and ``import``
``outputs``    every output option (``--out``, ``--objects``, ``--report``, ``--matrix``,
               ``--csv``, ``--ifc``, ``--plot``, ``--store``) pointed at an input through
               the same name (also ``./`` and absolute), a symlink (to the file, through a
               linked folder) and a hard link: must be refused, the input unchanged
``signals``    SIGINT / SIGTERM / SIGKILL sent while an output's temporary file exists
               (or a few seconds into an import): exit 130 / 143, no hidden temporary
               left (after SIGKILL: gone after the next run), output absent or complete
``models``     damaged design models: OBJ, PLY mesh, IFC (self-referencing placements,
               dangling references, cut files), bit flips, wrong extensions
``weights``    damaged checkpoints: card and state-dict edits, pickle payloads, flips
``projects``   damaged project folders: JSON, layer files and links, bad state values
``stores``     damaged tile stores: deleted or damaged tiles and chunks, a bad index
``scheduler``  ``--scheduler`` at a web server, a silent and a garbage server, a refused
               port and malformed addresses (loopback servers the campaign starts)
``params``     extreme values (1e-300, 1e300, 0, -1, nan, inf, 10**12) of numeric options

Checks of every case (see ``benchmarks/fuzz/checks.py``): exit status 0 or 2 (130/143
after INT/TERM) and the case's own expectation (e.g. "refused" = 2); on a non-zero exit
exactly one stderr line without a traceback, on exit 0 an empty stderr (and one JSON
object with ``--json``); every input byte-identical (SHA-256) and still there; no new
hidden temporary files; no hang past ``--timeout``; the largest process under
``--memory-mb``; no process outliving the run; no pickle payload run.

Usage (from the repository root)::

    .venv/bin/python benchmarks/fuzz_campaign.py                          # ~1,500 runs
    .venv/bin/python benchmarks/fuzz_campaign.py --runs 40 --only readers,models
    .venv/bin/python benchmarks/fuzz_campaign.py --runs 150 --out report.json --timeout 60

Options: ``--runs N`` (total, shared over the areas by weight, default 1500),
``--seed S`` (the same seed draws the same cases), ``--only AREA,...``, ``--out
report.json`` (every case with its command, exit, time, memory and failures),
``--timeout`` seconds per run (60), ``--memory-mb`` (1024), ``--rlimit-as-mb`` (cap
the address space of each run; off by default, torch maps far more than it uses),
``--keep`` (leave the case folders; the path is printed), ``--list`` (print the cases
without running them), ``--budget`` seconds (stop starting cases after this long).

It prints a line per failing case as it goes, then a table of findings (area, case,
command, what failed) and the summary line ``N passed, M failed``; the exit status is
1 when anything failed, else 0.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.fuzz.cases import AREAS, Context, allocate, area_cases, interleave  # noqa: E402
from benchmarks.fuzz.checks import Limits, run_case  # noqa: E402
from benchmarks.fuzz.seeds import SeedError, Seeds  # noqa: E402
from benchmarks.fuzz.services import Services  # noqa: E402


def _areas(text: str | None) -> list[str]:
    if not text:
        return list(AREAS)
    chosen = [a.strip() for a in text.split(",") if a.strip()]
    unknown = [a for a in chosen if a not in AREAS]
    if unknown:
        raise SystemExit(f"unknown area(s) {', '.join(unknown)}; known: {', '.join(AREAS)}")
    return chosen


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Fuzz campaign over BuildScan's command line (see the module docstring)."
    )
    parser.add_argument("--runs", type=int, default=1500, help="cases in all (default 1500)")
    parser.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    parser.add_argument("--only", metavar="AREA,...", help=f"areas among {','.join(AREAS)}")
    parser.add_argument("--out", metavar="REPORT.json", help="write the JSON report here")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per run (60)")
    parser.add_argument("--memory-mb", type=float, default=1024.0, help="peak RSS limit (1024)")
    parser.add_argument("--rlimit-as-mb", type=float, default=0.0, help="RLIMIT_AS cap (off)")
    parser.add_argument("--budget", type=float, default=0.0, help="stop after S seconds (off)")
    parser.add_argument("--keep", action="store_true", help="keep the case folders")
    parser.add_argument("--list", action="store_true", help="list the cases, run nothing")
    parser.add_argument("--workdir", metavar="DIR", help="where seeds and cases go (temp)")
    args = parser.parse_args(argv)
    args.areas = _areas(args.only)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    return args


def _short(text: str, width: int) -> str:
    text = " ".join(text.split())
    return text if len(text) <= width else text[: width - 3] + "..."


def findings_table(results: list[dict]) -> str:
    failed = [r for r in results if r["failures"]]
    if not failed:
        return "no findings"
    rows = [("area", "case", "command", "what failed")]
    for r in failed:
        rows.append(
            (r["area"], f"#{r['index']} {_short(r['case'], 58)}", _short(r["command"], 70),
             _short("; ".join(r["failures"]), 110))
        )  # fmt: skip
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    lines = []
    for i, row in enumerate(rows):
        lines.append("  ".join(cell.ljust(w) for cell, w in zip(row[:3], widths, strict=True))
                     + "  " + row[3])  # fmt: skip
        if i == 0:
            lines.append("-" * (sum(widths) + 6 + len("what failed")))
    return "\n".join(lines)


def summary_by_area(results: list[dict]) -> str:
    lines = []
    for area in AREAS:
        mine = [r for r in results if r["area"] == area]
        if mine:
            bad = sum(1 for r in mine if r["failures"])
            lines.append(f"  {area:<10} {len(mine) - bad:>4} passed {bad:>4} failed")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    root = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="buildscan-fuzz-"))
    root.mkdir(parents=True, exist_ok=True)
    seeds = Seeds(root / "seeds")
    services = Services()
    limits = Limits(timeout=args.timeout, memory_mb=args.memory_mb, rlimit_as_mb=args.rlimit_as_mb)
    started = time.monotonic()
    print(f"fuzz campaign: seed {args.seed}, {args.runs} runs over "
          f"{', '.join(f'{a} {n}' for a, n in allocate(args.runs, args.areas).items())}; "
          f"work in {root}", flush=True)  # fmt: skip
    skipped_areas: dict[str, str] = {}
    groups = []
    context = Context(seeds, services)
    for area, count in allocate(args.runs, args.areas).items():
        try:
            groups.append(area_cases(context, area, count, args.seed))
        except (SeedError, ImportError, OSError) as error:
            skipped_areas[area] = f"its seeds could not be built: {error}"
            print(f"skipping area {area}: {skipped_areas[area]}", flush=True)
    cases = interleave(groups)
    for name, reason in seeds.skipped.items():
        print(f"seed {name} skipped: {reason}", flush=True)
    if args.list:
        for case in cases:
            print(f"#{case.index} [{case.area}] {case.name}: {case.command}")
        return 0
    results: list[dict] = []
    for case in cases:
        if args.budget and time.monotonic() - started > args.budget:
            print(f"budget of {args.budget:g} s spent: {len(cases) - len(results)} cases not run",
                  flush=True)  # fmt: skip
            break
        folder = root / "cases" / f"{case.index:05d}"
        try:
            seen, failures = run_case(case, folder, limits)
        except Exception as error:  # noqa: BLE001 - a harness problem is reported, not fatal
            seen, failures = None, [f"harness error: {type(error).__name__}: {error}"]
        result = {
            "index": case.index,
            "area": case.area,
            "case": case.name,
            "command": case.command,
            "exit": seen.exit_code if seen else None,
            "seconds": round(seen.seconds, 2) if seen else None,
            "peak_mb": round(seen.peak_mb, 1) if seen else None,
            "signal_sent": seen.signal_sent if seen else False,
            "stderr": seen.stderr.strip()[-2000:] if seen else "",
            "failures": failures,
        }
        results.append(result)
        status = "FAIL" if failures else "ok"
        print(f"[{len(results)}/{len(cases)}] {status:4} {case.area:<9} #{case.index} "
              f"{_short(case.name, 70)} ({result['seconds']} s, exit {result['exit']})"
              + (f": {'; '.join(failures)}" if failures else ""), flush=True)  # fmt: skip
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    services.close()
    passed = sum(1 for r in results if not r["failures"])
    failed = len(results) - passed
    print()
    print(findings_table(results))
    print()
    print(summary_by_area(results))
    for area, reason in skipped_areas.items():
        print(f"  {area:<10} skipped: {reason}")
    for name, reason in seeds.skipped.items():
        print(f"  seed {name} skipped: {reason}")
    if args.out:
        report = {
            "seed": args.seed,
            "runs": args.runs,
            "areas": args.areas,
            "timeout": args.timeout,
            "memory_mb": args.memory_mb,
            "seconds": round(time.monotonic() - started, 1),
            "passed": passed,
            "failed": failed,
            "skipped_areas": skipped_areas,
            "skipped_seeds": seeds.skipped,
            "cases": results,
        }
        Path(args.out).write_text(json.dumps(report, indent=2), encoding="utf-8")
    if args.keep:
        print(f"case folders kept in {root / 'cases'}")
    elif not args.workdir:
        shutil.rmtree(root, ignore_errors=True)
    print(f"{passed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
