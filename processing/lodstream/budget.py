"""Point budgets that keep frames short on whatever renders them (GPU or software GL).

A frame of ``n`` points costs about ``fixed + per_point * n`` seconds: clearing, the
window's composition and VTK's own work are the fixed part, drawing the points the
rest. :class:`RenderCost` fits both from the frames the view has rendered (least
squares over the last few, once their point counts differ enough) and answers how
many points fit a target frame time. On software OpenGL (Xvfb + llvmpipe on a 2-core
machine) the fixed part alone is 40-60 ms and a point about 0.4 us, so budgets come
out near 10^5 points; on a desktop GPU they reach the fixed upper limits
(:data:`processing.lod.MOVING_BUDGET`, :data:`processing.lod.STILL_BUDGET`).
docs/level-of-detail.md has the measurements.

Examples
--------
>>> cost = RenderCost()
>>> for n, s in [(300_000, 0.165), (70_000, 0.070), (50_000, 0.061)]:
...     cost.observe(n, s)
>>> 50_000 <= cost.budget(0.07, high=6_000_000) < 120_000
True
"""

from __future__ import annotations

from collections import deque

import numpy as np

from processing.errors import InvalidParameterError
from processing.lod import MIN_FRAME_BUDGET

#: Frames remembered for the fit: enough to smooth a noisy machine, few enough to follow
#: a change (a window made larger, another program taking the cores).
SAMPLES = 24
#: The fit needs point counts that differ by this factor; until then the whole frame
#: time is taken as proportional to the points (an over-cautious budget, corrected as
#: soon as smaller frames are measured).
SPREAD = 1.5


class RenderCost:
    """Fixed and per-point frame cost, fitted from measured frames."""

    def __init__(self, samples: int = SAMPLES) -> None:
        if int(samples) < 2:
            raise InvalidParameterError(f"The frame fit needs >= 2 samples, got {samples}.")
        self._frames: deque[tuple[float, float]] = deque(maxlen=int(samples))

    def __len__(self) -> int:
        return len(self._frames)

    def observe(self, points: int, seconds: float) -> None:
        """One rendered frame of ``points`` points (0: an empty frame, its fixed cost) that
        took ``seconds``; a frame without a usable time is ignored."""
        if points >= 0 and np.isfinite(seconds) and seconds > 0:
            self._frames.append((float(points), float(seconds)))

    def model(self) -> tuple[float, float] | None:
        """``(fixed seconds, seconds per point)``, or None before a frame with points."""
        if not any(n for n, _ in self._frames):
            return None
        n, s = (np.array(v) for v in zip(*self._frames, strict=True))
        if n.max() >= SPREAD * n.min():
            slope, fixed = np.polyfit(n, s, 1)
            # A noisy fit may go below zero or above the fastest frame: clamp it.
            fixed = float(np.clip(fixed, 0.0, s.min()))
            some = n > 0
            slope = float(np.median(np.maximum(s[some] - fixed, 1e-9) / n[some]))
            return fixed, slope
        return 0.0, float(np.median(s[n > 0] / n[n > 0]))

    def budget(
        self,
        target_s: float,
        *,
        high: int,
        low: int = MIN_FRAME_BUDGET,
        previous: int | None = None,
    ) -> int:
        """Points that render in about ``target_s``, within ``low`` .. ``high``.

        With no frame measured yet the answer is ``previous`` (else ``high``); it moves
        at most by a factor of 2 from ``previous``, so one slow frame cannot halve the
        picture at once.
        """
        high = max(int(high), 1)
        low = min(int(low), high)
        model = self.model()
        if model is None:
            return int(previous if previous is not None else high)
        fixed, per_point = model
        budget = (float(target_s) - fixed) / per_point if target_s > fixed else low
        if previous is not None:
            budget = min(max(budget, previous / 2.0), previous * 2.0)
        return int(min(max(budget, low), high))
