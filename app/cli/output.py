"""How a command's result reaches stdout: one JSON object, or a short summary."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """numpy scalars/arrays, paths and tuples to plain JSON; NaN and infinity to null."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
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


def emit_result(
    args: argparse.Namespace, result: dict[str, Any], summary: Callable[[dict], str]
) -> None:
    if args.json:
        sys.stdout.write(json.dumps(jsonable(result)) + "\n")
    else:
        sys.stdout.write(summary(result).rstrip("\n") + "\n")


def format_number(value: float) -> str:
    return f"{value:.6g}"
