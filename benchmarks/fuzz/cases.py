"""The areas of the fuzz campaign and the cases each one draws.

Every area enumerates its case templates (input x mutation, command x option x
alias, ...), shuffles them with an RNG seeded by the campaign seed and the area
name, and takes as many as it is given, cycling with fresh random details when it
is given more. The mutation of a case runs in its ``prepare`` from the case's own
seed, so a case is the same whichever other areas run beside it.

Areas: ``readers``, ``outputs``, ``signals``, ``models``, ``weights``, ``projects``,
``stores``, ``scheduler``, ``params`` (see :data:`AREAS`).
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from benchmarks.fuzz import mutations as mut
from benchmarks.fuzz.checks import Case
from benchmarks.fuzz.seeds import Seeds, copy_seed
from benchmarks.fuzz.services import Services

#: Area name -> share of the runs (normalised over the areas chosen).
AREAS = {
    "readers": 0.32,
    "outputs": 0.14,
    "signals": 0.07,
    "models": 0.10,
    "weights": 0.07,
    "projects": 0.07,
    "stores": 0.07,
    "scheduler": 0.06,
    "params": 0.10,
}
TWO = frozenset({2})
#: A header that lies about sizes must be refused about as fast as Python starts.
BOMB_SECONDS = 10.0


@dataclass
class Context:
    seeds: Seeds
    services: Services


Prepare = Callable[[Path, random.Random], str | None]


def _case(area: str, name: str, argv: list[str], prepare: Prepare, seed: int, **kw) -> Case:
    """A Case whose prepare draws its random details from ``seed``; the detail it returns
    is appended to the case's name (so the report says exactly what was done)."""
    case = Case(area=area, name=name, argv=argv, prepare=lambda _folder: None, **kw)

    def run_prepare(folder: Path) -> None:
        detail = prepare(folder, random.Random(seed))
        if detail:
            case.name = f"{name}: {detail}"

    case.prepare = run_prepare
    return case


def _take(templates: list, count: int, rng: random.Random) -> Iterator[tuple[object, int]]:
    """``count`` templates: the shuffled list, again and again, each with its own seed."""
    if not templates or count <= 0:
        return
    order = list(templates)
    rng.shuffle(order)
    for i in range(count):
        if i and i % len(order) == 0:
            rng.shuffle(order)
        yield order[i % len(order)], rng.randrange(2**32)


def _copy(seed_path: Path, folder: Path, name: str | None = None) -> Path:
    return copy_seed(seed_path, folder / (name or seed_path.name))


# --- readers ----------------------------------------------------------------------------------
_TEXT = {"scan.xyz", "scan.csv", "scan_ascii.ply", "scan_ascii.pcd"}
_BINARY = {"scan_binary.ply", "scan_binary.pcd", "scan_compressed.pcd", "scan.las", "scan.laz",
           "scan14.las", "scan14.laz", "scan.npy", "scan.npz", "scan.e57"}  # fmt: skip


def _header_length(name: str, data: bytes) -> int:
    if name.endswith(".ply"):
        return max(mut.ply_header_end(data), 1)
    if name.endswith(".pcd"):
        return max(mut.pcd_header_end(data), 1)
    if name.endswith((".las", ".laz")):
        return min(len(data), 375)
    if name.endswith(".npy"):
        return 128
    if name.endswith(".e57"):
        return 1024
    return min(len(data), 200)


#: Header fields that only LAS 1.4 has (the 64-bit point count, the EVLR fields).
LAS14_ONLY = ("point count 10^12", "EVLR ")
#: Bombs a reader may survive: the body can happen to parse in the other encoding (and a
#: Fortran-ordered array of the same shape is a valid NPY, only transposed).
LENIENT_BOMBS = ("format ", "DATA ", "fortran order")


def _lenient(name: str, label: str) -> bool:
    """Whether a reader may accept the bomb: a swapped encoding can happen to parse, and
    LAS 1.4 readers rightly go by the 64-bit count, not the legacy 32-bit one."""
    return label.startswith(LENIENT_BOMBS) or ("14" in name and label.startswith("legacy "))


def _bombs(name: str) -> list[tuple[str, Callable[[bytes, random.Random], bytes]]]:
    """Header-field bombs for one seed: (label, data -> damaged data)."""
    big = 10**12
    if name.endswith((".las", ".laz")):
        las = [
            ("VLR count byte at offset 100 = 0xff", lambda d, r: mut.las_one_byte(d, 100, 0xFF)),
            ("VLR count 0xffffffff", lambda d, r: mut.las_set(d, "vlr_count", 2**32 - 1)),
            ("VLR count +1000", lambda d, r: mut.las_set(d, "vlr_count", 1000)),
            ("point count 10^12", lambda d, r: mut.las_set(d, "point_count", big)),
            ("legacy point count 2^32-1",
             lambda d, r: mut.las_set(d, "legacy_point_count", 2**32 - 1)),
            ("record length 0", lambda d, r: mut.las_set(d, "record_length", 0)),
            ("record length 65535", lambda d, r: mut.las_set(d, "record_length", 65535)),
            ("point data offset 2^32-1",
             lambda d, r: mut.las_set(d, "point_data_offset", 2**32 - 1)),
            ("point data offset 10", lambda d, r: mut.las_set(d, "point_data_offset", 10)),
            ("header size 65535", lambda d, r: mut.las_set(d, "header_size", 65535)),
            ("EVLR count 2^32-1", lambda d, r: mut.las_set(d, "evlr_count", 2**32 - 1)),
            ("EVLR count 1 at offset 2^63", lambda d, r: mut.las_set(
                mut.las_set(d, "evlr_offset", 2**63), "evlr_count", 1)),
            ("point format 99", lambda d, r: mut.las_set(d, "point_format", 99)),
            ("x scale NaN", lambda d, r: mut.las_set(d, "x_scale", float("nan"))),
            ("x scale inf", lambda d, r: mut.las_set(d, "x_scale", float("inf"))),
            ("x scale 0", lambda d, r: mut.las_set(d, "x_scale", 0.0)),
            ("x offset NaN", lambda d, r: mut.las_set(d, "x_offset", float("nan"))),
        ]  # fmt: skip
        if "14" not in name:
            # Before LAS 1.4 the header ends at byte 227: these bytes are VLR or point data.
            las = [b for b in las if not b[0].startswith(LAS14_ONLY)]
        return las
    if name.endswith(".ply"):
        counts = [str(big), "-5", "-1", str(2**64), "abc", str(2**31)]
        out = [(f"element vertex {c}", lambda d, r, c=c: mut.ply_set_count(d, "vertex", c))
               for c in counts]  # fmt: skip
        swap = "ascii" if "binary" in name else "binary_little_endian"
        out.append((f"format {swap}", lambda d, r, s=swap: mut.ply_set_format(d, s + " 1.0")))
        out.append(("format binary_big_endian",
                    lambda d, r: mut.ply_set_format(d, "binary_big_endian 1.0")))  # fmt: skip
        return out
    if name.endswith(".pcd"):
        out = []
        for value in (str(big), "-5", "0", str(2**64)):
            out.append((f"POINTS {value}", lambda d, r, v=value: mut.pcd_set(d, "POINTS", v)))
            out.append((
                f"WIDTH and POINTS {value}",
                lambda d, r, v=value: mut.pcd_set(mut.pcd_set(d, "POINTS", v), "WIDTH", v),
            ))  # fmt: skip
        out += [
            ("SIZE 4 4 4 4 1000000", lambda d, r: mut.pcd_set(d, "SIZE", "4 4 4 4 1000000")),
            ("COUNT 1 1 1 1 10^9", lambda d, r: mut.pcd_set(d, "COUNT", "1 1 1 1 1000000000")),
            ("COUNT -1 1 1 1 1", lambda d, r: mut.pcd_set(d, "COUNT", "-1 1 1 1 1")),
            ("TYPE X F F F F", lambda d, r: mut.pcd_set(d, "TYPE", "X F F F F")),
            ("HEIGHT 10^12", lambda d, r: mut.pcd_set(d, "HEIGHT", str(big))),
        ]
        own = {"ascii": "ascii", "binary": "binary", "compressed": "binary_compressed"}
        mine = next(v for k, v in own.items() if k in name)
        for other in ("ascii", "binary", "binary_compressed"):
            if other != mine:
                out.append((f"DATA {other}", lambda d, r, o=other: mut.pcd_set(d, "DATA", o)))
        if "compressed" in name:
            out += [
                ("uncompressed size 4 GB",
                 lambda d, r: mut.pcd_compressed_sizes(d, None, 2**32 - 1)),
                ("compressed size 4 GB",
                 lambda d, r: mut.pcd_compressed_sizes(d, 2**32 - 1, None)),
                ("both sizes 0", lambda d, r: mut.pcd_compressed_sizes(d, 0, 0)),
            ]  # fmt: skip
        return out
    if name.endswith(".npy"):
        return [
            ("shape (10^12, 3)", lambda d, r: mut.npy_rewrite(d, shape=(big, 3))),
            ("shape (-5, 3)", lambda d, r: mut.npy_rewrite(d, shape=(-5, 3))),
            ("shape (2000, 3, 10^9)", lambda d, r: mut.npy_rewrite(d, shape=(2000, 3, 10**9))),
            ("dtype object", lambda d, r: mut.npy_rewrite(d, descr="|O")),
            ("dtype complex", lambda d, r: mut.npy_rewrite(d, descr="<c16")),
            ("shape (10^6, 3), data short", lambda d, r: mut.npy_rewrite(d, shape=(10**6, 3))),
            ("fortran order", lambda d, r: mut.npy_rewrite(d, fortran_order=True)),
        ]
    if name.endswith(".npz"):

        def member_bomb(data: bytes, rng: random.Random, shape) -> bytes:
            members = mut.npz_members(data)
            key = "points.npy" if "points.npy" in members else next(iter(members))
            members[key] = mut.npy_rewrite(members[key], shape=shape)
            return mut.npz_pack(members)

        def drop_points(data: bytes, rng: random.Random) -> bytes:
            members = mut.npz_members(data)
            members.pop("points.npy", None)
            return mut.npz_pack(members)

        def object_member(data: bytes, rng: random.Random) -> bytes:
            members = mut.npz_members(data)
            members["points.npy"] = mut.npy_rewrite(members["points.npy"], descr="|O")
            return mut.npz_pack(members)

        return [
            ("points member shape (10^12, 3)", lambda d, r: member_bomb(d, r, (big, 3))),
            ("points member shape (-5, 3)", lambda d, r: member_bomb(d, r, (-5, 3))),
            ("no points member", drop_points),
            ("points member dtype object", object_member),
        ]
    return []


def _nonfinite(name: str, data: bytes, rng: random.Random) -> tuple[bytes, str]:
    token = rng.choice([b"nan", b"inf", b"-inf", b"1e400", b"NaN"])
    value = {b"nan": float("nan"), b"NaN": float("nan"), b"inf": float("inf"),
             b"-inf": float("-inf"), b"1e400": float("inf")}[token]  # fmt: skip
    if name in _TEXT:
        skip = _header_length(name, data) if name.endswith((".ply", ".pcd")) else 0
        return mut.text_nonfinite(data, rng, token, skip=skip)
    if name == "scan_binary.ply":
        return mut.ply_binary_nonfinite(data, rng, value)
    if name == "scan_binary.pcd":
        end = mut.pcd_header_end(data)
        n = (len(data) - end) // 20
        index, axis = rng.randrange(n), rng.randrange(3)
        return mut.overwrite(data, end + index * 20 + axis * 4, struct.pack("<f", value)), (
            f"point {index} coordinate {'xyz'[axis]} set to {value!r}"
        )
    if name == "scan_compressed.pcd":
        from processing.io.lzf import lzf_decompress

        end = mut.pcd_header_end(data)
        size, raw_size = struct.unpack_from("<II", data, end)
        raw = bytearray(lzf_decompress(data[end + 8 : end + 8 + size], raw_size))
        n = raw_size // 20
        index, axis = rng.randrange(n), rng.randrange(3)
        struct.pack_into("<f", raw, axis * n * 4 + index * 4, value)
        body = mut.lzf_literal(bytes(raw))
        return data[:end] + struct.pack("<II", len(body), raw_size) + body, (
            f"point {index} coordinate {'xyz'[axis]} set to {value!r}"
        )
    if name == "scan.npy":
        _header, _start, body = mut.npy_header(data)
        index = rng.randrange((len(data) - body) // 8)
        return mut.overwrite(data, body + index * 8, struct.pack("<d", value)), (
            f"value {index} set to {value!r}"
        )
    if name == "scan.npz":
        members = mut.npz_members(data)
        points = members["points.npy"]
        _header, _start, body = mut.npy_header(points)
        index = rng.randrange((len(points) - body) // 8)
        members["points.npy"] = mut.overwrite(points, body + index * 8, struct.pack("<d", value))
        return mut.npz_pack(members), f"points value {index} set to {value!r}"
    if name.endswith((".las", ".laz")):
        field = rng.choice(["min_x", "max_x", "x_offset", "z_scale"])
        return mut.las_set(data, field, value), f"header {field} set to {value!r}"
    return data, "no coordinates to poison"


def readers(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    scans = ctx.seeds.scans()
    templates = []
    for name in scans:
        kinds = ["truncate", "bitflip", "bitflip-header", "nonfinite", "wrong-extension"]
        kinds += [f"bomb:{i}" for i in range(len(_bombs(name)))]
        if name in _TEXT:
            kinds.append("truncate-mid-number")
        templates += [(name, kind) for kind in kinds]
    templates.append(("bomb.npz", "inflate"))
    all_names = list(scans)
    cases = []
    for (name, kind), seed in _take(templates, count, rng):

        def prepare(folder: Path, r: random.Random, name=name, kind=kind) -> str | None:
            if kind == "inflate":
                _copy(ctx.seeds.npz_bomb(), folder, "input.npz")
                return "a 1.4 GB array of zeros deflated to a few MB"
            data = scans[name].read_bytes()
            suffix = Path(name).suffix
            target = "input" + suffix
            detail = None
            if kind == "truncate":
                data, detail = mut.truncate(data, r, header_bytes=_header_length(name, data))
            elif kind == "truncate-mid-number":
                data, detail = mut.truncate_mid_number(data, r)
            elif kind == "bitflip":
                data, detail = mut.flip_bits(data, r, r.choice([1, 2, 8, 64]))
            elif kind == "bitflip-header":
                data, detail = mut.flip_bits(
                    data, r, r.choice([1, 3]), within=_header_length(name, data)
                )
            elif kind == "nonfinite" and name == "scan.e57":
                # E57 pages carry checksums, so the value goes in through pye57, which
                # refuses NaN and inf (and raises IndexError writing +-1e300): the largest
                # values it writes stand in for them.
                from benchmarks.fuzz.seeds import write_e57

                points, intensity = (a.copy() for a in ctx.seeds.scan_arrays)
                index, value = r.randrange(len(points)), r.choice([3e38, -3e38, 1e30])
                points[index, r.randrange(3)] = value
                write_e57(folder / target, points, intensity)
                (folder / "target.txt").write_text(target, encoding="utf-8")
                return f"point {index} has a coordinate {value!r}"
            elif kind == "nonfinite":
                data, detail = _nonfinite(name, data, r)
            elif kind == "wrong-extension":
                other = r.choice([n for n in all_names if Path(n).suffix != suffix] + ["x.dat"])
                target = "input" + (Path(other).suffix if other != "x.dat" else ".dat")
                if r.random() < 0.15:
                    target = "input"
                detail = f"{name} content named {target}"
            elif kind.startswith("bomb:"):
                _label, bomb = _bombs(name)[int(kind[5:])]
                data = bomb(data, r)
            (folder / target).write_bytes(data)
            (folder / "target.txt").write_text(target, encoding="utf-8")
            return detail

        # The file name is only known after prepare; both commands read 'input*'.
        expect = None
        max_seconds = None
        if kind.startswith("bomb:") or kind == "inflate":
            expect, max_seconds = TWO, BOMB_SECONDS
            if kind != "inflate" and _lenient(name, _bombs(name)[int(kind[5:])][0]):
                expect = None
        elif kind == "truncate-mid-number" or (kind == "truncate" and name in _BINARY):
            expect = TWO
        case = _reader_case(name, kind, prepare, seed, expect, max_seconds, rng)
        cases.append(case)
    return cases


def _reader_case(name, kind, prepare, seed, expect, max_seconds, rng) -> Case:
    """``info`` (or, for LAS/LAZ/E57, sometimes ``import``) of the damaged file, whose
    name prepare picks: the argv is completed once the folder is ready."""
    importable = name.endswith((".las", ".laz", ".e57")) and kind != "wrong-extension"
    use_import = importable and rng.random() < (0.5 if kind.startswith("bomb:") else 0.3)
    argv: list[str] = []
    label = _bombs(name)[int(kind[5:])][0] if kind.startswith("bomb:") else kind
    case = _case(
        "readers",
        f"{name} {label}",
        argv,
        prepare,
        seed,
        expect_exit=expect,
        max_seconds=max_seconds,
    )
    inner = case.prepare

    def prepare_and_name(folder: Path) -> None:
        inner(folder)
        target = (
            (folder / "target.txt").read_text(encoding="utf-8")
            if (folder / "target.txt").exists()
            else "input.npz"
        )
        (folder / "target.txt").unlink(missing_ok=True)
        if use_import:
            argv[:] = ["import", target, "--store", "out.tiles", "--json"]
        else:
            argv[:] = ["info", target, "--json"]

    case.prepare = prepare_and_name
    if use_import:
        case.outputs = ("out.tiles",)
        case.no_output_on_failure = True
    return case


# --- outputs pointed at inputs ----------------------------------------------------------------
@dataclass(frozen=True)
class _Target:
    label: str
    argv: tuple[str, ...]  # with {X} where the aliased output goes
    inputs: tuple[str, ...]  # seed keys copied in
    aliased: str  # which input the output points at


def _output_targets() -> list[_Target]:
    """Every output option aimed at an input; where an option insists on an extension the
    input is given that format (a CSV scan for ``--objects``), so the refusal must come
    from the aliasing, not from the name."""
    scan, obj, ply = "site.laz", "site_design.obj", "site_design.ply"
    src, init, facade, weights = "site_moved.laz", "init.txt", "facade.laz", "tiny.pt"
    t = []

    def add(label, argv, inputs, aliased):
        t.append(_Target(label, tuple(argv), tuple(inputs), aliased))

    for tiled in ((), ("--workers", "1")):
        tag = " tiled" if tiled else ""
        heights = () if tiled else ("--heights", "1")
        pre = ["preprocess", scan, "--voxel", "0.5", *tiled, "--out", "{X}"]
        add(f"preprocess --out{tag}", pre, [scan], scan)
        planes = ["planes", scan, "--distance", "0.1", *heights, *tiled, "--out", "{X}"]
        add(f"planes --out{tag}", planes, [scan], scan)
        add(f"distance --out{tag}", ["distance", scan, obj, *tiled, "--out", "{X}"],
            [scan, obj], scan)  # fmt: skip
    for option in ("--objects", "--report"):
        for aliased in ("site.csv", obj):
            role = "scan" if aliased == "site.csv" else "model"
            add(f"distance {option} at the {role}", ["distance", "site.csv", obj, option, "{X}"],
                ["site.csv", obj], aliased)  # fmt: skip
    add("distance --out at the PLY model", ["distance", scan, ply, "--out", "{X}"],
        [scan, ply], ply)  # fmt: skip
    for aliased in (src, scan):
        role = "source" if aliased == src else "target"
        add(f"register --out at the {role}", ["register", src, scan, "--out", "{X}"],
            [src, scan], aliased)  # fmt: skip
    for aliased in ("site_moved.txt", "site.txt"):
        role = "source" if aliased == "site_moved.txt" else "target"
        add(f"register --matrix at the {role}",
            ["register", "site_moved.txt", "site.txt", "--matrix", "{X}"],
            ["site_moved.txt", "site.txt"], aliased)  # fmt: skip
    add("register --matrix at --init", ["register", src, scan, "--init", init, "--matrix", "{X}"],
        [src, scan, init], init)  # fmt: skip
    add("register --out at --init", ["register", src, scan, "--init", init, "--out", "{X}"],
        [src, scan, init], init)  # fmt: skip
    add("denoise --out", ["denoise", scan, "--method", "threshold", "--out", "{X}"], [scan], scan)
    add("denoise --report", ["denoise", "site.csv", "--method", "threshold", "--out",
        "kept.laz", "--report", "{X}"], ["site.csv"], "site.csv")  # fmt: skip
    add("curtainwall --out", ["curtainwall", facade, "--out", "{X}"], [facade], facade)
    add("curtainwall --csv", ["curtainwall", "facade.csv", "--csv", "{X}"], ["facade.csv"],
        "facade.csv")  # fmt: skip
    add("curtainwall --ifc", ["curtainwall", facade, "--ifc", "{X}"], [facade], facade)
    add("quality --out", ["quality", scan, "--out", "{X}"], [scan], scan)
    add("classify --out", ["classify", scan, "--weights", weights, "--threads", "1", "--out",
        "{X}"], [scan, weights], scan)  # fmt: skip
    add("train --out at --init-weights", ["train", scan, "--labels", "truth_class", "--epochs",
        "1", "--crops-per-epoch", "1", "--batch", "1", "--crop", "256", "--init-weights",
        weights, "--out", "{X}"], [scan, weights], weights)  # fmt: skip
    add("import --store at the scan", ["import", scan, "--store", "{X}"], [scan], scan)
    add("bench-registration --out", ["bench-registration", "scan.csv", "--scenarios",
        "baseline", "--methods", "icp", "--repeats", "1", "--max-points", "1000", "--out",
        "{X}"], ["scan.csv"], "scan.csv")  # fmt: skip
    return t


def _seed_paths(ctx: Context, names) -> dict[str, Path]:
    paths: dict[str, Path] = {}
    for name in names:
        if name in ("site.laz", "site_design.obj", "site_design.ply"):
            paths[name] = ctx.seeds.site()[
                {"site.laz": "scan", "site_design.obj": "obj", "site_design.ply": "ply"}[name]
            ]
        elif name == "site_design.ifc":
            paths[name] = ctx.seeds.site()["ifc"]
        elif name == "site_moved.laz":
            paths[name] = ctx.seeds.moved_site()
        elif name == "init.txt":
            paths[name] = ctx.seeds.matrix()
        elif name == "facade.laz":
            paths[name] = ctx.seeds.facade()
        elif name == "tiny.pt":
            paths[name] = ctx.seeds.checkpoint()
        elif name == "site.tiles":
            paths[name] = ctx.seeds.store()
        elif name == "big.las":
            paths[name] = ctx.seeds.big_scan()
        elif name == "scan.csv":
            paths[name] = ctx.seeds.scans()["scan.csv"]
        elif Path(name).suffix in (".csv", ".txt", ".ply"):
            stem = Path(name).stem
            original = _seed_paths(ctx, [f"{stem}.laz"])[f"{stem}.laz"]
            paths[name] = ctx.seeds.converted(original, Path(name).suffix)
        else:
            raise KeyError(name)
    return paths


def outputs(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    targets = [(t, mode) for t in _output_targets() for mode in ("same", "symlink", "hardlink")]
    cases = []
    for (target, mode), seed in _take(targets, count, rng):
        paths = _seed_paths(ctx, target.inputs)
        pick = random.Random(seed)
        aliased = target.aliased
        if mode == "same":
            spelling = pick.choice(["exact", "dot", "absolute"])
            shown = {"exact": aliased, "dot": f"./{aliased}", "absolute": "{ABS}/" + aliased}[
                spelling
            ]
        elif mode == "symlink":
            spelling = pick.choice(["file link", "folder link"])
            shown = f"alias_{aliased}" if spelling == "file link" else f"here/{aliased}"
        else:
            spelling = "hard link"
            shown = f"alias_{aliased}"
        argv = [a.replace("{X}", shown) for a in target.argv]

        def prepare(folder: Path, r, paths=paths, mode=mode, spelling=spelling, aliased=aliased,
                    argv=argv) -> str | None:  # fmt: skip
            for name, path in paths.items():
                _copy(path, folder, name)
            if mode == "symlink" and spelling == "file link":
                os.symlink(aliased, folder / f"alias_{aliased}")
            elif mode == "symlink":
                os.symlink(".", folder / "here")
            elif mode == "hardlink":
                os.link(folder / aliased, folder / f"alias_{aliased}")
            argv[:] = [a.replace("{ABS}", str(folder)) for a in argv]
            return None

        cases.append(
            _case(
                "outputs", f"{target.label} via {spelling}", argv, prepare, seed, expect_exit=TWO
            )  # fmt: skip
        )
    return cases


# --- signals mid-write --------------------------------------------------------------------------
def signals(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    jobs = [
        ("generate --out", ["generate", "--kind", "hall", "--points", "1500000", "--out",
         "gen.laz"], [], "gen.laz"),
        ("preprocess --out laz", ["preprocess", "big.las", "--voxel", "0.02", "--out",
         "out.laz"], ["big.las"], "out.laz"),
        ("preprocess --out ply", ["preprocess", "big.las", "--sor", "8,2", "--out", "out.ply"],
         ["big.las"], "out.ply"),
        ("preprocess tiled --out", ["preprocess", "big.las", "--voxel", "0.02", "--workers",
         "1", "--out", "out.laz"], ["big.las"], "out.laz"),
        ("import --store", ["import", "big.las", "--store", "big.tiles"], ["big.las"],
         "big.tiles"),
        ("distance --out", ["distance", "big.las", "site_design.obj", "--out", "d.laz"],
         ["big.las", "site_design.obj"], "d.laz"),
    ]  # fmt: skip
    templates = [(job, sig, existing) for job in jobs for sig in ("INT", "TERM", "KILL")
                 for existing in (False, True)]  # fmt: skip
    cases = []
    for ((label, argv, inputs, out), sig, existing), seed in _take(templates, count, rng):
        if existing and out.endswith(".tiles"):
            existing = False
        paths = _seed_paths(ctx, inputs)
        pick = random.Random(seed)
        delay = pick.choice([0.0, 0.05, 0.2, 0.6])
        watch = None if out.endswith(".tiles") else out
        if watch is None:
            delay = pick.choice([1.0, 2.0, 3.5])

        def prepare(folder: Path, r, paths=paths, out=out, existing=existing) -> str | None:
            for name, path in paths.items():
                _copy(path, folder, name)
            if existing:
                old = {".ply": "scan_binary.ply"}.get(Path(out).suffix, "scan" + Path(out).suffix)
                _copy(ctx.seeds.scans()[old], folder, out)
                return "over an existing output"
            return None

        when = f"{delay:g} s after the temporary appeared" if watch else f"after {delay:g} s"
        cases.append(
            _case(
                "signals",
                f"SIG{sig} {label} {when}",
                list(argv),
                prepare,
                seed,
                signal=sig,
                watch=watch,
                signal_delay=delay,
                outputs=(out,),
                may_change=(out,) if existing else (),
                check_memory=False,
                rerun_after_kill=sig == "KILL",
            )  # fmt: skip
        )
    return cases


# --- damaged design models -----------------------------------------------------------------------
def _obj_mutations() -> list[tuple[str, Callable[[str, random.Random], str], bool]]:
    """(label, text -> damaged text, must be refused)."""

    def append(line):
        return lambda t, r: t.rstrip("\n") + "\n" + line + "\n"

    return [
        ("face index out of range", append("f 1 2 99999"), True),
        ("negative index out of range", append("f -99999 1 2"), True),
        ("f 0 1 2 before any vertex", lambda t, r: "f 0 1 2\n" + t, True),
        ("face index 0", append("f 0 1 2"), True),
        ("NaN vertex", lambda t, r: t.replace("\nv ", "\nv nan 0 0\nv ", 1), True),
        ("inf vertex", lambda t, r: t.replace("\nv ", "\nv 1e400 0 0\nv ", 1), True),
        ("huge index 10^30", append("f 1 2 1000000000000000000000000000000"), True),
        ("UTF-8 BOM", lambda t, r: "\ufeff" + t, "reads"),
        ("no faces", lambda t, r: "\n".join(x for x in t.splitlines() if not x.startswith("f")),
         False),
        ("cut mid-line", lambda t, r: t[: r.randrange(len(t) // 3, len(t))], False),
        ("non-numeric vertex", lambda t, r: t.replace("\nv ", "\nv a b c\nv ", 1), True),
    ]  # fmt: skip


def _ply_mesh_mutations() -> list[tuple[str, Callable[[str, random.Random], str], bool]]:
    def header_and_body(text):
        head, _, body = text.partition("end_header\n")
        return head + "end_header\n", body.splitlines()

    def face_index(value):
        def apply(text, r):
            head, lines = header_and_body(text)
            n_vertex = int(re.search(r"element vertex (\d+)", head).group(1))
            i = r.randrange(n_vertex, len(lines))
            parts = lines[i].split()
            parts[1 + r.randrange(int(parts[0]))] = str(value)
            lines[i] = " ".join(parts)
            return head + "\n".join(lines) + "\n"

        return apply

    def nan_vertex(text, r):
        head, lines = header_and_body(text)
        lines[r.randrange(int(re.search(r"element vertex (\d+)", head).group(1)))] = "nan 0 0"
        return head + "\n".join(lines) + "\n"

    def drop_faces(text, r):
        head, lines = header_and_body(text)
        keep = len(lines) - r.randrange(1, 20)
        return head + "\n".join(lines[:keep]) + "\n"

    return [
        ("face index out of range", face_index(99999), True),
        ("negative face index", face_index(-3), True),
        ("NaN vertex", nan_vertex, True),
        ("truncated: faces missing", drop_faces, True),
        ("element vertex -5",
         lambda t, r: re.sub(r"element vertex \d+", "element vertex -5", t, count=1), True),
        ("element face 10^12", lambda t, r: re.sub(r"element face \d+", "element face "
         "1000000000000", t, count=1), True),
    ]  # fmt: skip


def _ifc_mutations() -> list[tuple[str, Callable[[str, random.Random], str], bool]]:
    def self_placement(text, r):
        lines = [m for m in re.finditer(r"#(\d+)=IFCLOCALPLACEMENT\(([^,]*),", text)]
        m = r.choice(lines)
        return text[: m.start(2)] + f"#{m.group(1)}" + text[m.end(2) :]

    def placement_cycle(text, r):
        found = list(re.finditer(r"#(\d+)=IFCLOCALPLACEMENT\(([^,]*),", text))
        if len(found) < 2:
            return self_placement(text, r)
        a, b = r.sample(found, 2)
        first, second = sorted((a, b), key=lambda m: m.start())
        # Rewrite the later one first so the earlier offsets stay valid.
        other_of = {first: second, second: first}
        for m in (second, first):
            text = text[: m.start(2)] + f"#{other_of[m].group(1)}" + text[m.end(2) :]
        return text

    def dangling(text, r):
        products = list(re.finditer(r"#\d+=IFC(?:WALL|SLAB)\(([^\n]*)\);", text))
        m = r.choice(products)
        refs = list(re.finditer(r"#\d+", m.group(1)))
        ref = r.choice(refs)
        start = m.start(1) + ref.start()
        return text[:start] + "#999999" + text[start + len(ref.group(0)) :]

    def cut_before_end(text, r):
        lines = text.splitlines()
        end = next(i for i, line in enumerate(lines) if line.startswith("ENDSEC") and i > 10)
        keep = r.randrange(max(1, end - 15), end)
        return "\n".join(lines[:keep]) + "\n"

    def cut_mid_line(text, r):
        data_at = text.find("DATA;")
        return text[: r.randrange(data_at + 10, len(text) - 40)]

    return [
        ("placement refers to itself", self_placement, True),
        ("two placements refer to each other", placement_cycle, True),
        ("dangling reference in a product", dangling, True),
        ("cut before END-ISO-10303-21", cut_before_end, True),
        ("cut mid-line", cut_mid_line, True),
    ]


SCRIPT = "<script>alert(1)</script>"
#: Where a name that reaches the HTML report can come from.
HTML_NAMES = ("OBJ object name", "IFC element name", "scan file name", "model file name")


def _html_case(ctx: Context, index: int, seed: int) -> Case:
    site = ctx.seeds.site()
    where = HTML_NAMES[index]
    scan_name = "site.laz"
    model_name = "design.obj"
    if where == "scan file name":
        scan_name = "<script>alert(1)<.laz"
    if where == "model file name":
        model_name = "<script>alert(1)<.obj"
    if where == "IFC element name":
        model_name = "design.ifc"
    argv = ["distance", scan_name, model_name, "--report", "r.html"]

    def prepare(folder: Path, r) -> str | None:
        _copy(site["scan"], folder, scan_name)
        if where == "IFC element name" and "ifc" in site:
            text = site["ifc"].read_text(encoding="utf-8").replace("'Pier-0'", f"'{SCRIPT}'")
            (folder / model_name).write_text(text, encoding="utf-8")
            return None
        text = site["obj"].read_text(encoding="utf-8")
        if where == "OBJ object name":
            text = f"o {SCRIPT}\ng {SCRIPT}\n" + text
        (folder / model_name).write_text(text, encoding="utf-8")
        return None

    return _case("models", f"HTML report: {where} is markup", argv, prepare, seed,
                 must_not_contain=(("r.html", "<script>alert(1)"),))  # fmt: skip


def models(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    site = ctx.seeds.site()
    templates: list[tuple[str, str, int]] = []
    families = {"obj": _obj_mutations(), "ply": _ply_mesh_mutations()}
    if "ifc" in site:
        families["ifc"] = _ifc_mutations()
    for kind, family in families.items():
        templates += [(kind, "semantic", i) for i in range(len(family))]
        templates += [(kind, "bitflip", 0), (kind, "truncate", 0), (kind, "wrong-extension", 0)]
    templates += [("html", "html", i) for i in range(len(HTML_NAMES))]
    cases = []
    for (kind, how, index), seed in _take(templates, count, rng):
        if how == "html":
            cases.append(_html_case(ctx, index, seed))
            continue
        model_name = f"design.{kind}"
        argv = ["distance", "site.laz", model_name, "--json"]
        expect = None
        label = how
        if how == "semantic":
            label, _fn, must_refuse = families[kind][index]
            expect = {True: TWO, False: None, "reads": frozenset({0})}[must_refuse]

        def prepare(folder: Path, r, kind=kind, how=how, index=index, argv=argv) -> str | None:
            _copy(site["scan"], folder, "site.laz")
            data = site[kind].read_bytes()
            detail = None
            name = f"design.{kind}"
            if how == "semantic":
                _label, fn, _must = families[kind][index]
                data = fn(data.decode("utf-8"), r).encode("utf-8")
            elif how == "bitflip":
                data, detail = mut.flip_bits(data, r, r.choice([1, 4, 16]))
            elif how == "truncate":
                data, detail = mut.truncate(data, r, header_bytes=300)
            else:
                name = "design." + r.choice([e for e in ("obj", "ply", "ifc", "stl", "glb")
                                             if e != kind])  # fmt: skip
                detail = f"{kind} content named {name}"
                argv[2] = name
            (folder / name).write_bytes(data)
            return detail

        cases.append(
            _case(
                "models",
                f"{kind} {label}",
                argv,
                prepare,
                seed,
                expect_exit=expect,
                max_seconds=30.0,
            )  # fmt: skip
        )
    return cases


# --- damaged weights ------------------------------------------------------------------------------
_MARKER = "PAYLOAD_RAN"


class _Payload:
    """Unpickling this calls open(MARKER, 'w'): proof that a checkpoint ran code."""

    def __reduce__(self):
        import builtins

        return (builtins.open, (_MARKER, "w"))


def _weight_edits() -> list[tuple[str, Callable[[dict], object], bool]]:
    """(label, payload -> damaged payload, must be refused) for torch.save'd checkpoints."""
    import torch

    def without(key):
        return lambda p: {k: v for k, v in p.items() if k != key}

    def card(edit):
        def apply(p):
            p = dict(p)
            p["card"] = dict(p["card"])
            edit(p["card"])
            return p

        return apply

    def config(key, value):
        return card(lambda c: c.update(config={**c["config"], key: value}))

    def state(edit):
        def apply(p):
            p = dict(p)
            p["state_dict"] = dict(p["state_dict"])
            edit(p["state_dict"])
            return p

        return apply

    def first_float(sd):
        return next(k for k, v in sd.items() if v.is_floating_point() and v.numel() > 4)

    def perturb(sd):
        key = first_float(sd)
        tensor = sd[key].clone()
        tensor.view(-1)[3] += 0.5
        sd[key] = tensor

    def reshape(sd):
        key = first_float(sd)
        sd[key] = torch.zeros(sd[key].numel() + 1)

    def nan(sd):
        key = first_float(sd)
        tensor = sd[key].clone()
        tensor.view(-1)[0] = float("nan")
        sd[key] = tensor

    return [
        ("no card", without("card"), True),
        ("no state_dict", without("state_dict"), True),
        ("format of another tool", lambda p: {**p, "format": "other-1"}, True),
        ("payload is a list", lambda p: [p["card"], p["state_dict"]], True),
        ("unknown config key", config("bogus", 1), True),
        ("card names pointnet2", card(lambda c: c.update(architecture="pointnet2")), True),
        ("card names an unknown architecture", card(lambda c: c.update(architecture="resnet")),
         True),
        ("config k is a string", config("k", "16"), True),
        ("encoder widths are a string", config("encoder_widths", "abc"), True),
        ("n_classes 0", config("n_classes", 0), True),
        ("encoder widths of 24,000", config("encoder_widths", [24000, 24000]), True),
        ("stem width 10^9", config("stem_width", 10**9), True),
        ("crop_points is text", card(lambda c: c.update(crop_points="many")), True),
        ("voxel_size -1", card(lambda c: c.update(voxel_size=-1.0)), True),
        ("features do not match in_channels", card(lambda c: c.update(
            features=["xyz", "rgb", "intensity", "height"])), True),
        ("classes table is damaged", card(lambda c: c.update(classes={"classes": "x"})), True),
        ("a weight changed after saving", state(perturb), True),
        ("a weight has the wrong shape", state(reshape), True),
        ("a weight is missing", state(lambda sd: sd.pop(next(iter(sd)))), True),
        ("an extra weight", state(lambda sd: sd.update(extra=torch.zeros(3))), True),
        ("a NaN weight", state(nan), False),
    ]  # fmt: skip


#: Ways a checkpoint can smuggle code: each must be refused without running it.
PICKLE_VARIANTS = ("card object", "legacy format", "plain pickle", "state-dict value",
                   "numpy object array", "whole module", "protocol-0 os.system")  # fmt: skip


def _write_pickle_payload(target: Path, variant: str, checkpoint: Path) -> None:
    import pickle

    import numpy as np
    import torch

    good = torch.load(checkpoint, map_location="cpu", weights_only=True)
    if variant == "card object":
        torch.save({**good, "card": _Payload()}, target)
    elif variant == "legacy format":
        torch.save({**good, "card": _Payload()}, target, _use_new_zipfile_serialization=False)
    elif variant == "plain pickle":
        target.write_bytes(pickle.dumps({**good, "card": _Payload()}))
    elif variant == "state-dict value":
        torch.save({**good, "state_dict": {**good["state_dict"], "x": _Payload()}}, target)
    elif variant == "numpy object array":
        torch.save({**good, "extra": np.array([_Payload()], dtype=object)}, target)
    elif variant == "whole module":
        from processing.semantic.checkpoint import load_checkpoint

        network = load_checkpoint(checkpoint).network
        network.payload = _Payload()
        try:
            torch.save(network, target)
        except (pickle.PicklingError, AttributeError, TypeError):
            # The network's classes are built at run time and may not pickle by name.
            torch.save({"module": _Payload(), **good}, target)
    else:
        target.write_bytes(b"cos\nsystem\n(S'touch " + _MARKER.encode() + b"'\ntR.")


def weights(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    checkpoint = ctx.seeds.checkpoint()
    scan = ctx.seeds.site()["scan"]
    edits = _weight_edits()
    templates = [("edit", i) for i in range(len(edits))]
    templates += [("pickle", v) for v in PICKLE_VARIANTS]
    templates += [("truncate", 0), ("bitflip", 0), ("bitflip", 1), ("not a checkpoint", 0)]
    cases = []
    for (how, index), seed in _take(templates, count, rng):
        if how == "edit":
            label, _edit, must = edits[index]
        elif how == "pickle":
            label, must = f"pickle payload ({index})", True
        else:
            label, must = how, how in ("truncate", "not a checkpoint")
        argv = ["classify", "site.laz", "--weights", "w.pt", "--threads", "1", "--json"]

        def prepare(folder: Path, r, how=how, index=index) -> str | None:
            import torch

            _copy(scan, folder, "site.laz")
            target = folder / "w.pt"
            detail = None
            if how == "edit":
                payload = torch.load(checkpoint, map_location="cpu", weights_only=True)
                torch.save(edits[index][1](payload), target)
            elif how == "pickle":
                _write_pickle_payload(target, index, checkpoint)
            elif how == "truncate":
                data, detail = mut.truncate(checkpoint.read_bytes(), r)
                target.write_bytes(data)
            elif how == "bitflip":
                data, detail = mut.flip_bits(checkpoint.read_bytes(), r, [1, 8][index])
                target.write_bytes(data)
            else:
                shutil.copyfile(scan, target)
                detail = "a LAZ scan named w.pt"
            return detail

        cases.append(
            _case(
                "weights",
                label,
                argv,
                prepare,
                seed,
                expect_exit=TWO if must else None,
                marker=_MARKER,
                max_seconds=60.0,
            )  # fmt: skip
        )
    return cases


# --- damaged projects -------------------------------------------------------------------------------
PROJECT_DRIVER = r"""
import sys
from processing.errors import BuildScanError
def fail(message, code):
    sys.stderr.write("buildscan: error: " + " ".join(str(message).split()) + "\n")
    sys.exit(code)
from processing.project import load_project
try:
    project = load_project(sys.argv[1])
except BuildScanError as error:
    fail(error, 2)
# The window restores what load_project returned; a refusal there must leave the
# session as it was (here: one sentinel layer).
try:
    from app.state import SessionState
except ImportError:
    sys.exit(0)
import numpy as np
from processing.cloud import PointCloud
session = SessionState()
session.add_cloud(PointCloud(np.zeros((3, 3)), name="sentinel"))
try:
    session.restore_project(project.layers, dict(project.state or {}))
except BuildScanError as error:
    names = [layer.cloud.name for layer in session.layers]
    if names != ["sentinel"]:
        fail(f"the session was changed before the project was refused: {error}", 1)
    fail(error, 2)
"""


def _project_mutations() -> list[tuple[str, Callable[[Path, random.Random], str | None], bool]]:
    def document(edit):
        def apply(folder: Path, r) -> None:
            path = folder / "project.json"
            doc = json.loads(path.read_text(encoding="utf-8"))
            edit(doc, folder)
            path.write_text(json.dumps(doc), encoding="utf-8")

        return apply

    def state_key(key, value):
        return document(lambda d, f: d["state"].update({key: value}))

    def layer_file(value):
        return document(lambda d, f: d["layers"][0].update(file=value))

    def raw(edit):
        def apply(folder: Path, r) -> str | None:
            path = folder / "project.json"
            data, detail = edit(path.read_bytes(), r)
            path.write_bytes(data)
            return detail

        return apply

    def outside_link(folder: Path, r) -> None:
        outside = folder.parent / "outside.npz"
        shutil.copyfile(folder / "layer_000.npz", outside)
        (folder / "layer_000.npz").unlink()
        os.symlink(outside, folder / "layer_000.npz")

    def layer_damage(edit):
        def apply(folder: Path, r) -> str | None:
            path = folder / "layer_000.npz"
            data, detail = edit(path.read_bytes(), r)
            path.write_bytes(data)
            return detail

        return apply

    deep = "[" * 100000 + "]" * 100000
    return [
        ("project.json truncated", raw(lambda d, r: mut.truncate(d, r)), True),
        ("project.json bit flips", raw(lambda d, r: mut.flip_bits(d, r, r.choice([1, 4]))),
         False),
        ("project.json nested 100,000 deep", raw(lambda d, r: (
            d.replace(b'"history": []', b'"history": ' + deep.encode()), None)), True),
        ("project.json is not JSON", raw(lambda d, r: (b"\x00\xff not json", None)), True),
        ("format of another tool", document(lambda d, f: d.update(format="other")), True),
        ("version 99", document(lambda d, f: d.update(version=99)), True),
        ("layers is a string", document(lambda d, f: d.update(layers="layer_000.npz")), True),
        ("layer file missing", lambda f, r: (f / "layer_000.npz").unlink(), True),
        ("layer file symlinked outside the folder", outside_link, True),
        ("layer path ../x.npz", layer_file("../layer_000.npz"), True),
        ("layer path absolute", layer_file("/etc/passwd"), True),
        ("layer path with a backslash", layer_file("..\\layer_000.npz"), True),
        ("layer path with NUL", layer_file("layer_000.npz\u0000x"), True),
        ("layer archive truncated", layer_damage(lambda d, r: mut.truncate(d, r)), True),
        ("layer archive bit flips", layer_damage(lambda d, r: mut.flip_bits(d, r, 4)), False),
        ("class_colours not a mapping", state_key("class_colours", [1, 2]), False),
        ("class_colours bad code", state_key("class_colours", {"truth": {"x": "#ff0000"}}),
         False),
        ("class_colours bad colour", state_key("class_colours", {"truth": {"1": "#zzzzzz"}}),
         False),
        ("class_colours field is text", state_key("class_colours", {"truth": "red"}), False),
        ("hidden_classes bad code", state_key("hidden_classes", {"truth": ["a"]}), False),
        ("hidden_classes field is a number", state_key("hidden_classes", {"truth": 5}), False),
        ("point_size is text", state_key("point_size", "big"), False),
        ("point_size is null", state_key("point_size", None), False),
        ("point_size -1", state_key("point_size", -1), False),
        ("point_size 1e308", state_key("point_size", 1e308), False),
        ("state is a list", document(lambda d, f: d.update(state=[1, 2])), False),
        ("layers state entry is text", state_key("layers", ["x", 3]), False),
        ("current is 10^12", state_key("current", 10**12), False),
    ]  # fmt: skip


def projects(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    project = ctx.seeds.project()
    edits = _project_mutations()
    cases = []
    for index, seed in _take(list(range(len(edits))), count, rng):
        label, edit, must = edits[index]

        def prepare(folder: Path, r, edit=edit) -> str | None:
            target = _copy(project, folder, "survey")
            return edit(target, r)

        cases.append(
            _case("projects", label, ["-c", PROJECT_DRIVER, "survey"], prepare, seed,
                  program="python", expect_exit=TWO if must else None, max_seconds=30.0)
        )  # fmt: skip
    return cases


# --- damaged tile stores -------------------------------------------------------------------------------
def _store_commands() -> list[tuple[str, list[str], list[str]]]:
    out = ["--out", "o.laz"]
    return [
        ("preprocess", ["preprocess", "--store", "site.tiles", "--voxel", "0.5", "--workers", "1",
                        *out], []),
        ("distance", ["distance", "--store", "site.tiles", "site_design.obj", "--workers", "1",
                      *out], ["site_design.obj"]),
        ("planes", ["planes", "--store", "site.tiles", "--distance", "0.1",
                    "--sample", "2000", "--workers", "1", *out], []),
        ("register", ["register", "site.tiles", "site.laz", "--sample", "2000", *out],
         ["site.laz"]),
    ]  # fmt: skip


def _store_mutations() -> list[tuple[str, Callable[[Path, random.Random], str | None], bool]]:
    def tiles(folder: Path) -> list[Path]:
        return sorted(p for p in (folder / "tiles").iterdir() if p.is_dir())

    def read_arrays(folder: Path) -> set[str]:
        """The arrays every run reads: the coordinates (a registration from a sample reads
        neither point ids nor fields)."""
        return {"points"}

    def array_of(chunk: Path, folder: Path) -> str:
        parts = chunk.relative_to(folder).parts  # tiles/TILE/ARRAY/c/...
        return parts[2]

    def chunk_files(folder: Path, arrays: set[str] | None = None) -> list[Path]:
        chunks = sorted(
            p for p in folder.rglob("*")
            if p.is_file() and "c" in p.relative_to(folder).parts[3:4]
        )  # fmt: skip
        return [c for c in chunks if arrays is None or array_of(c, folder) in arrays]

    def delete_tile(folder: Path, r) -> str:
        tile = r.choice(tiles(folder))
        shutil.rmtree(tile)
        return f"tile {tile.name} deleted"

    def delete_chunk(folder: Path, r) -> str:
        # Zarr reads a missing chunk of a field as zeros (it may legitimately be absent);
        # coordinates and point ids are written whole, so a lost chunk of theirs is refused.
        chunk = r.choice(chunk_files(folder, read_arrays(folder)))
        chunk.unlink()
        return f"{chunk.relative_to(folder)} deleted"

    def chunk_edit(edit):
        def apply(folder: Path, r) -> str:
            # Every chunk carries a CRC-32C: any change to one that a run reads is refused.
            chunk = r.choice(chunk_files(folder, read_arrays(folder)))
            data, detail = edit(chunk.read_bytes(), r)
            chunk.write_bytes(data)
            return f"{chunk.relative_to(folder)} {detail}"

        return apply

    def delete_array_meta(folder: Path, r) -> str:
        used = read_arrays(folder)  # an array no run reads may go unnoticed
        metas = sorted(m for m in folder.glob("tiles/*/*/zarr.json") if m.parent.name in used)
        meta = r.choice(metas)
        meta.unlink()
        return f"{meta.relative_to(folder)} deleted"

    def attributes(edit):
        def apply(folder: Path, r) -> None:
            path = folder / "zarr.json"
            doc = json.loads(path.read_text(encoding="utf-8"))
            edit(doc["attributes"])
            path.write_text(json.dumps(doc), encoding="utf-8")

        return apply

    def drop(key):
        return attributes(lambda a: a.pop(key, None))

    def put(key, value):
        return attributes(lambda a: a.update({key: value}))

    def grid(key, value):
        return attributes(lambda a: a["grid"].update({key: value}))

    def first_tile(key, value):
        return attributes(lambda a: next(iter(a["tiles"].values())).update({key: value}))

    def empty_folder(folder: Path, r) -> None:
        for path in list(folder.iterdir()):
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()

    def index_raw(edit):
        def apply(folder: Path, r) -> str | None:
            path = folder / "zarr.json"
            data, detail = edit(path.read_bytes(), r)
            path.write_bytes(data)
            return detail

        return apply

    return [
        ("a tile deleted", delete_tile, True),
        ("a chunk deleted", delete_chunk, True),
        ("a chunk truncated", chunk_edit(lambda d, r: mut.truncate(d, r)), True),
        ("a chunk bit-flipped", chunk_edit(lambda d, r: mut.flip_bits(d, r, 4)), True),
        ("an array's metadata deleted", delete_array_meta, True),
        ("index without shift", drop("shift"), True),
        ("index without tiles", drop("tiles"), True),
        ("index without grid", drop("grid"), True),
        ("index without fields", drop("fields"), True),
        ("index shift is text", put("shift", "abc"), True),
        ("index shift has 2 values", put("shift", [1.0, 2.0]), True),
        ("index tiles is a list", put("tiles", [1, 2]), True),
        ("index grid shape negative", grid("shape", [-1, 2]), True),
        ("index grid shape 10^6 x 10^6", grid("shape", [10**6, 10**6]), True),
        ("index tile size 0", grid("tile_size", 0), True),
        ("index tile size is text", grid("tile_size", "x"), True),
        ("index tile count -5", first_tile("count", -5), True),
        ("index tile count 10^12", first_tile("count", 10**12), True),
        ("index format of another tool", put("format", "other"), True),
        ("index truncated", index_raw(lambda d, r: mut.truncate(d, r)), True),
        ("index nested 100,000 deep", index_raw(lambda d, r: (
            d.replace(b'"sources"', b'"deep": ' + b"[" * 100000 + b"]" * 100000 + b', "sources"'),
            None)), True),
        ("store folder empty", empty_folder, True),
    ]  # fmt: skip


def stores(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    store = ctx.seeds.store()
    commands = _store_commands()
    edits = _store_mutations()
    templates = [(c, e) for c in range(len(commands)) for e in range(len(edits))]
    cases = []
    for (command, edit), seed in _take(templates, count, rng):
        label, argv, inputs = commands[command]
        what, fn, must = edits[edit]
        paths = _seed_paths(ctx, inputs)

        def prepare(folder: Path, r, fn=fn, paths=paths) -> str | None:
            for name, path in paths.items():
                _copy(path, folder, name)
            target = _copy(store, folder, "site.tiles")
            return fn(target, r)

        cases.append(
            _case(
                "stores",
                f"{label}: {what}",
                list(argv),
                prepare,
                seed,
                expect_exit=TWO if must else None,
                outputs=("o.laz",),
                no_output_on_failure=True,
                max_seconds=120.0,
            )  # fmt: skip
        )
    return cases


# --- scheduler addresses --------------------------------------------------------------------------
MALFORMED = ["", " ", "tcp://", "tcp://127.0.0.1", "tcp://127.0.0.1:notaport",
             "tcp://127.0.0.1:99999", "tcp://127.0.0.1:-1", "tcp://256.256.256.256:8786",
             "tcp://no-such-host.invalid:8786", "http://127.0.0.1:8786", "127.0.0.1:",
             "tcp://[::1", "inproc://nothing", "ucx://127.0.0.1:8786",
             "tcp://127.0.0.1:0", "tcp://127.0.0.1:8786/path?x=1"]  # fmt: skip


def scheduler(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    site = ctx.seeds.site()
    commands = [
        ("preprocess", ["preprocess", "site.laz", "--voxel", "0.5", "--out", "o.laz"]),
        ("planes", ["planes", "site.laz", "--distance", "0.1", "--out",
                    "o.laz"]),
        ("distance", ["distance", "site.laz", "site_design.obj", "--out", "o.laz"]),
        ("denoise", ["denoise", "site.laz", "--epochs", "1", "--train-sample", "500",
                     "--sample", "1000", "--out", "o.laz"]),
        ("classify", ["classify", "site.laz", "--weights", "tiny.pt", "--threads", "1",
                      "--out", "o.laz"]),
        ("preprocess --store", ["preprocess", "--store", "site.tiles", "--voxel", "0.5",
                                "--out", "o.laz"]),
    ]  # fmt: skip
    kinds = ["http", "silent", "garbage", "refused"] + [f"malformed:{m}" for m in MALFORMED]
    templates = [(c, k) for c in range(len(commands)) for k in kinds]
    cases = []
    for (command, kind), seed in _take(templates, count, rng):
        label, argv = commands[command]
        argv = list(argv)
        if kind.startswith("malformed:"):
            address, shown = kind.split(":", 1)[1], repr(kind.split(":", 1)[1])
        else:
            address, shown = "{" + kind + "}", f"a {kind} server" if kind != "refused" else (
                "a refused port")  # fmt: skip
        argv += ["--scheduler", address]
        needs_store = "--store" in argv

        def prepare(folder: Path, r, argv=argv, needs_store=needs_store) -> str | None:
            _copy(site["scan"], folder, "site.laz")
            _copy(site["obj"], folder, "site_design.obj")
            if "tiny.pt" in argv:
                _copy(ctx.seeds.checkpoint(), folder, "tiny.pt")
            if needs_store:
                _copy(ctx.seeds.store(), folder, "site.tiles")
            addresses = ctx.services.addresses()
            argv[:] = [addresses.get(a[1:-1], a) if a.startswith("{") else a for a in argv]
            return None

        slow_ok = kind in ("http", "silent", "garbage")
        cases.append(
            _case(
                "scheduler",
                f"{label} --scheduler {shown}",
                argv,
                prepare,
                seed,
                expect_exit=TWO,
                max_seconds=60.0 if slow_ok else 20.0,
                outputs=("o.laz",),
                no_output_on_failure=True,
            )  # fmt: skip
        )
    return cases


# --- extreme parameters ---------------------------------------------------------------------------
EXTREMES = ["1e-300", "1e300", "0", "-1", "nan", "inf", "100000", "1000000000000"]


def _parameter_table() -> list[tuple[str, list[str], list[str], str, str]]:
    """(command label, base argv, inputs, option, value template with {v})."""
    scan, obj = "site.laz", "site_design.obj"
    rows = []

    def add(label, base, inputs, option, template="{v}"):
        rows.append((label, base, inputs, option, template))

    pre = ["preprocess", scan, "--out", "o.laz"]
    add("preprocess", pre, [scan], "--voxel")
    add("preprocess", pre, [scan], "--sor", "{v},2")
    add("preprocess", pre, [scan], "--sor", "8,{v}")
    add("preprocess", pre, [scan], "--smooth")
    add("preprocess tiled", [*pre, "--workers", "1", "--voxel", "0.5"], [scan], "--tile")
    planes = ["planes", scan, "--out", "o.laz", "--heights", "1"]
    for option in ("--distance", "--min-inliers", "--max-planes", "--confidence",
                   "--max-iterations", "--min-width", "--seed"):  # fmt: skip
        add("planes", planes, [scan], option)
    add("planes", ["planes", scan, "--out", "o.laz", "--distance", "0.1"], [scan], "--heights")
    gen = ["generate", "--kind", "temple", "--points", "2000", "--out", "g.laz"]
    for option in ("--points", "--noise", "--outliers", "--seed"):
        add("generate", gen, [], option)
    add("generate", gen, [], "--origin", "{v},0,0")
    add("generate site", ["generate", "--kind", "site", "--points", "2000", "--out", "g.laz"],
        [], "--displaced")  # fmt: skip
    dist = ["distance", scan, obj]
    add("distance", dist, [scan, obj], "--max-distance")
    add("distance", dist, [scan, obj], "--thresholds", "{v},0.5")
    add("distance", dist, [scan, obj], "--thresholds", "0.1,{v}")
    reg = ["register", "site_moved.laz", scan]
    for option in ("--scale", "--iterations", "--seed"):
        add("register", reg, ["site_moved.laz", scan], option)
    den = ["denoise", scan, "--epochs", "1", "--train-sample", "500", "--out", "o.laz"]
    for option in ("--clusters", "--epochs", "--train-sample", "--kl-weight"):
        add("denoise", den, [scan], option)
    for option in ("--radius", "--distance"):
        add("quality", ["quality", scan], [scan], option)
    for option in ("--line-threshold", "--min-inliers", "--iterations", "--merge"):
        add("curtainwall", ["curtainwall", "facade.laz"], ["facade.laz"], option)
    for option in ("--points", "--noise"):
        add("make-facade", ["make-facade", "--points", "5000", "--out", "f.laz"], [], option)
    for option in ("--count", "--points", "--stations"):
        add("make-scenes", ["make-scenes", "--kind", "site", "--count", "1", "--points", "1000",
                            "--out", "scenes"], [], option)  # fmt: skip
    for option in ("--crop", "--threads"):
        add("classify", ["classify", scan, "--weights", "tiny.pt"], [scan, "tiny.pt"], option)
    train = ["train", scan, "--labels", "truth_class", "--epochs", "1", "--crops-per-epoch", "1",
             "--batch", "1", "--crop", "256", "--out", "w.pt"]  # fmt: skip
    for option in ("--epochs", "--batch", "--lr", "--crop", "--crops-per-epoch", "--voxel",
                   "--validation"):  # fmt: skip
        add("train", train, [scan], option)
    for option in ("--tile", "--chunk"):
        add("import", ["import", scan, "--store", "s.tiles"], [scan], option)
    bench = ["bench-registration", scan, "--scenarios", "baseline", "--methods", "icp",
             "--repeats", "1", "--max-points", "1000"]  # fmt: skip
    for option in ("--repeats", "--scale", "--threshold", "--max-points", "--shift-scale"):
        add("bench-registration", bench, [scan], option)
    return rows


def params(ctx: Context, count: int, rng: random.Random) -> list[Case]:
    rows = _parameter_table()
    templates = [(r, v) for r in range(len(rows)) for v in EXTREMES]
    cases = []
    for (row, value), seed in _take(templates, count, rng):
        label, base, inputs, option, template = rows[row]
        argv = list(base)
        shown = template.replace("{v}", value)
        # A later occurrence wins in argparse, so the extreme value overrides the base's.
        argv += [option, shown]
        paths = _seed_paths(ctx, inputs)

        def prepare(folder: Path, r, paths=paths) -> str | None:
            for name, path in paths.items():
                _copy(path, folder, name)
            return None

        cases.append(_case("params", f"{label} {option} {shown}", argv, prepare, seed))
    return cases


BUILDERS: dict[str, Callable[[Context, int, random.Random], list[Case]]] = {
    "readers": readers,
    "outputs": outputs,
    "signals": signals,
    "models": models,
    "weights": weights,
    "projects": projects,
    "stores": stores,
    "scheduler": scheduler,
    "params": params,
}


def allocate(total: int, areas: list[str]) -> dict[str, int]:
    """``total`` runs shared over ``areas`` by their weights (largest remainders; each area
    gets at least one when there are enough runs)."""
    if total < len(areas):
        # Fewer runs than areas: one run each for the heaviest areas.
        heaviest = sorted(areas, key=lambda a: -AREAS[a])[:total]
        return {a: 1 for a in areas if a in heaviest}
    weights = {a: AREAS[a] for a in areas}
    scale = sum(weights.values())
    exact = {a: total * w / scale for a, w in weights.items()}
    counts = {a: max(1, int(v)) for a, v in exact.items()}
    left = total - sum(counts.values())
    for area in sorted(areas, key=lambda a: exact[a] - int(exact[a]), reverse=True):
        if left <= 0:
            break
        counts[area] += 1
        left -= 1
    return counts


def interleave(groups: list[list[Case]]) -> list[Case]:
    """The cases of all areas taken in turn (so a campaign cut short has run every area),
    numbered in that order."""
    cases: list[Case] = []
    longest = max((len(g) for g in groups), default=0)
    for i in range(longest):
        cases += [group[i] for group in groups if i < len(group)]
    for index, case in enumerate(cases):
        case.index = index
    return cases


def area_cases(ctx: Context, area: str, count: int, seed: int) -> list[Case]:
    """``count`` cases of one area, drawn from the campaign ``seed``."""
    return BUILDERS[area](ctx, count, random.Random(f"{seed}/{area}"))


def build_cases(ctx: Context, total: int, areas: list[str], seed: int) -> list[Case]:
    """The campaign's cases: ``total`` shared over ``areas``, interleaved and numbered."""
    return interleave(
        [area_cases(ctx, area, count, seed) for area, count in allocate(total, areas).items()]
    )
