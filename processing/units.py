"""Scene units.

Almost every BuildScan parameter is in the scan's own units (distance
thresholds, voxel sizes). The few defaults that are physical lengths (the 0.5 m
minimum plane width that keeps columns whole, the 2 m minimum storey height of
the threshold suggestion) are given in metres and scaled with these factors.
"""

from __future__ import annotations

#: Scene units per metre. US survey feet: 1200/3937 m exactly.
UNITS_PER_METRE: dict[str, float] = {
    "m": 1.0,
    "cm": 100.0,
    "mm": 1000.0,
    "ft": 1 / 0.3048,
    "us-ft": 3937 / 1200,
}

UNIT_NAMES: dict[str, str] = {
    "m": "metres",
    "cm": "centimetres",
    "mm": "millimetres",
    "ft": "feet",
    "us-ft": "US survey feet",
}
