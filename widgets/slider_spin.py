"""A slider and a spin box that edit one number together."""

from __future__ import annotations

import math

from PySide6.QtCore import QSignalBlocker, Qt, Signal
from PySide6.QtWidgets import QDoubleSpinBox, QHBoxLayout, QSlider, QWidget

SLIDER_STEPS = 1000


class SliderSpin(QWidget):
    """``slider_<name>`` for quick dragging, ``spin_<name>`` for exact values.

    ``log=True`` spaces the slider logarithmically (thresholds spanning
    millimetres to metres). ``value_changed`` fires once per user change.
    """

    value_changed = Signal(float)

    def __init__(
        self,
        name: str,
        minimum: float,
        maximum: float,
        *,
        decimals: int = 3,
        step: float = 0.01,
        log: bool = False,
        suffix: str = "",
        tooltip: str = "",
        parent: QWidget | None = None,
    ) -> None:
        super().__init__(parent)
        self.setObjectName(f"sliderspin_{name}")
        self._log = log
        self._minimum = float(minimum)
        self._maximum = float(maximum)
        self.slider = QSlider(Qt.Orientation.Horizontal, self)
        self.slider.setObjectName(f"slider_{name}")
        self.slider.setRange(0, SLIDER_STEPS)
        self.slider.setMinimumWidth(110)
        self.spin = QDoubleSpinBox(self)
        self.spin.setObjectName(f"spin_{name}")
        self.spin.setDecimals(decimals)
        self.spin.setSingleStep(step)
        self.spin.setRange(minimum, maximum)
        self.spin.setSuffix(suffix)
        self.spin.setKeyboardTracking(False)
        self.spin.setMinimumWidth(92)
        self.spin.setAlignment(Qt.AlignmentFlag.AlignRight)
        if tooltip:
            self.slider.setToolTip(tooltip)
            self.spin.setToolTip(tooltip)
        layout = QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.slider, 1)
        layout.addWidget(self.spin)
        self.slider.valueChanged.connect(self._on_slider_changed)
        self.spin.valueChanged.connect(self._on_spin_changed)
        self._sync_slider()

    # mapping ----------------------------------------------------------------------
    def _to_slider(self, value: float) -> int:
        lo, hi = self._minimum, self._maximum
        if hi <= lo:
            return 0
        if self._log and lo > 0:
            t = (math.log(max(value, lo)) - math.log(lo)) / (math.log(hi) - math.log(lo))
        else:
            t = (value - lo) / (hi - lo)
        return int(round(min(max(t, 0.0), 1.0) * SLIDER_STEPS))

    def _from_slider(self, position: int) -> float:
        lo, hi = self._minimum, self._maximum
        t = position / SLIDER_STEPS
        if self._log and lo > 0:
            return math.exp(math.log(lo) + t * (math.log(hi) - math.log(lo)))
        return lo + t * (hi - lo)

    def _sync_slider(self) -> None:
        with QSignalBlocker(self.slider):
            self.slider.setValue(self._to_slider(self.spin.value()))

    # slots ------------------------------------------------------------------------
    def _on_slider_changed(self, position: int) -> None:
        with QSignalBlocker(self.spin):
            self.spin.setValue(self._from_slider(position))
        self.value_changed.emit(self.spin.value())

    def _on_spin_changed(self, value: float) -> None:
        self._sync_slider()
        self.value_changed.emit(value)

    # API --------------------------------------------------------------------------
    def value(self) -> float:
        return self.spin.value()

    def set_value(self, value: float) -> None:
        """Set without emitting ``value_changed`` (used when syncing from the state)."""
        with QSignalBlocker(self.spin):
            self.spin.setValue(float(value))
        self._sync_slider()

    def set_range(self, minimum: float, maximum: float) -> None:
        """Change the slider's span; the spin box keeps a wider range for typed values."""
        self._minimum, self._maximum = float(minimum), float(max(maximum, minimum + 1e-9))
        with QSignalBlocker(self.spin):
            self.spin.setRange(min(self.spin.minimum(), minimum), max(self.spin.maximum(), maximum))
        self._sync_slider()

    def slider_range(self) -> tuple[float, float]:
        return self._minimum, self._maximum
