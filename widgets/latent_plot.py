"""Scatter plot of a 2-D latent space coloured by cluster, with clickable clusters.

Embedded matplotlib (Qt Agg canvas). At most :data:`MAX_PLOTTED` points are drawn
(an even stride over the cloud, so every cluster keeps its shape); a click picks the
cluster of the nearest drawn point. Methods run on the GUI thread.
"""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
from matplotlib.figure import Figure
from PySide6.QtCore import Signal
from PySide6.QtWidgets import QSizePolicy, QVBoxLayout, QWidget

#: Most latent points drawn: enough to show every cluster's shape, few enough to redraw at once.
MAX_PLOTTED = 20_000
#: Colours of up to 20 clusters (matplotlib's tab20, recognisable and ordered).
CLUSTER_CMAP = "tab20"


def cluster_colour(cluster: int) -> tuple[int, int, int]:
    """The plot's colour of ``cluster`` as 0-255 RGB (tables and the viewport use the same)."""
    from matplotlib import colormaps

    r, g, b, _ = colormaps[CLUSTER_CMAP](int(cluster) % 20)
    return int(255 * r), int(255 * g), int(255 * b)


class LatentPlot(QWidget):
    """The latent scatter. ``cluster_clicked(cluster, extend)`` fires on a click (Ctrl extends)."""

    cluster_clicked = Signal(int, bool)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("plot_latent")
        self.figure = Figure(figsize=(3.2, 2.6), dpi=90, layout="constrained")
        self.canvas = FigureCanvasQTAgg(self.figure)
        self.canvas.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.canvas.setMinimumHeight(200)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.canvas)
        self.axes = self.figure.add_subplot(111)
        self.points = np.zeros((0, 2))
        self.labels = np.zeros(0, dtype=np.int64)
        self.selected: frozenset[int] = frozenset()
        self.canvas.mpl_connect("button_press_event", self._on_press)
        self._draw()

    @property
    def n_plotted(self) -> int:
        return len(self.points)

    def set_data(self, latent: np.ndarray | None, labels: np.ndarray | None) -> None:
        """Show ``latent`` (N, 2) coloured by ``labels`` (N,); None clears the plot."""
        if latent is None or labels is None or not len(latent):
            self.points, self.labels = np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
        else:
            stride = max(1, int(np.ceil(len(latent) / MAX_PLOTTED)))
            self.points = np.asarray(latent[::stride, :2], dtype=np.float64)
            self.labels = np.asarray(labels[::stride], dtype=np.int64)
        self.selected = frozenset()
        self._draw()

    def set_selected(self, clusters) -> None:
        self.selected = frozenset(int(c) for c in clusters)
        self._draw()

    def _draw(self) -> None:
        axes = self.axes
        axes.clear()
        axes.set_xlabel("latent 1", fontsize=8)
        axes.set_ylabel("latent 2", fontsize=8)
        axes.tick_params(labelsize=7)
        if not len(self.points):
            axes.text(
                0.5,
                0.5,
                "Run the VAE to see its latent space",
                ha="center",
                va="center",
                transform=axes.transAxes,
                fontsize=8,
                color="0.4",
            )
            self.canvas.draw_idle()
            return
        colours = np.array([cluster_colour(c) for c in range(20)], dtype=np.float64) / 255.0
        rgba = np.ones((len(self.points), 4))
        rgba[:, :3] = colours[self.labels % 20]
        if self.selected:
            chosen = np.isin(self.labels, list(self.selected))
            rgba[~chosen, 3] = 0.12
            sizes = np.where(chosen, 6.0, 2.0)
        else:
            rgba[:, 3] = 0.6
            sizes = np.full(len(self.points), 3.0)
        axes.scatter(self.points[:, 0], self.points[:, 1], s=sizes, c=rgba, linewidths=0)
        for cluster in np.unique(self.labels):
            centre = np.median(self.points[self.labels == cluster], axis=0)
            axes.annotate(
                str(int(cluster)),
                centre,
                fontsize=8,
                ha="center",
                va="center",
                weight="bold" if cluster in self.selected else "normal",
            )
        self.canvas.draw_idle()

    def cluster_at(self, x: float, y: float) -> int | None:
        """The cluster of the drawn point nearest to data coordinates (x, y)."""
        if not len(self.points):
            return None
        span = np.ptp(self.points, axis=0)
        span[span == 0] = 1.0
        d = (((self.points - [x, y]) / span) ** 2).sum(axis=1)
        return int(self.labels[int(np.argmin(d))])

    def _on_press(self, event) -> None:
        if event.inaxes is not self.axes or event.xdata is None:
            return
        cluster = self.cluster_at(event.xdata, event.ydata)
        if cluster is not None:
            extend = bool(event.key and "control" in str(event.key))
            self.cluster_clicked.emit(cluster, extend)
