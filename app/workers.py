"""The one way BuildScan runs long work off the GUI thread.

A :class:`Worker` wraps a core function ``fn(*args, progress=..., cancel=...,
**kwargs)`` in a ``QRunnable``; its :class:`WorkerSignals` (living on the GUI
thread) announce ``started``, ``progress``, ``returned``, ``errored``,
``aborted`` and finally ``finished``. Cancellation is cooperative: the core
function polls ``cancel()`` and raises ``OperationCancelled``. A cancelled job
never delivers: the result is dropped on the GUI thread even if it finished in
the same instant the user pressed Cancel. :class:`WorkerPool` keeps references
to running workers so neither they nor their signals are collected early.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

from PySide6.QtCore import QObject, QRunnable, QThreadPool, Signal, Slot

from processing.errors import OperationCancelled

#: Progress is forwarded to the GUI at most this often (seconds); core loops may call it per chunk.
PROGRESS_INTERVAL = 0.05


class WorkerSignals(QObject):
    """Signals of one worker; created on (and delivered to) the GUI thread."""

    started = Signal()
    progress = Signal(float, str)
    returned = Signal(object)
    errored = Signal(object)  # the exception; its traceback text is in ``details``
    aborted = Signal()
    finished = Signal()

    # Emitted from the worker thread, received here on the GUI thread, where the
    # cancel flag is checked once more before anything is delivered.
    _done = Signal(str, object)
    _progress_raw = Signal(float, str)

    def __init__(self, worker: Worker) -> None:
        super().__init__()
        self._worker = worker
        self._done.connect(self._on_done)
        self._progress_raw.connect(self._on_progress)

    @Slot(float, str)
    def _on_progress(self, fraction: float, message: str) -> None:
        if not self._worker.is_cancelled:
            self.progress.emit(fraction, message)

    @Slot(str, object)
    def _on_done(self, outcome: str, payload: object) -> None:
        worker = self._worker
        if worker.is_cancelled or outcome == "aborted":
            worker.state = "aborted"
            self.aborted.emit()
        elif outcome == "returned":
            worker.state = "returned"
            self.returned.emit(payload)
        else:
            worker.state = "errored"
            self.errored.emit(payload)
        self.finished.emit()


class Worker(QRunnable):
    """Runs ``fn`` on the thread pool with ``progress`` and ``cancel`` keyword arguments.

    ``name`` is shown in the status bar. Construct and connect on the GUI thread.
    """

    def __init__(
        self,
        fn: Callable[..., Any],
        *args: Any,
        name: str = "",
        pass_progress: bool = True,
        pass_cancel: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__()
        self.setAutoDelete(False)
        self.fn = fn
        self.args = args
        self.kwargs = kwargs
        self.name = name or getattr(fn, "__name__", "job")
        self.pass_progress = pass_progress
        self.pass_cancel = pass_cancel
        self.signals = WorkerSignals(self)
        self.state = "pending"
        self.details = ""
        self._cancel_event = threading.Event()
        self._last_progress = 0.0

    # cancellation ----------------------------------------------------------------------
    def cancel(self) -> None:
        """Ask the job to stop; it will emit ``aborted`` and never ``returned``."""
        self._cancel_event.set()

    @property
    def is_cancelled(self) -> bool:
        return self._cancel_event.is_set()

    @property
    def is_done(self) -> bool:
        return self.state in {"returned", "errored", "aborted"}

    # worker thread ---------------------------------------------------------------------
    def _report(self, fraction: float, message: str = "") -> None:
        now = time.monotonic()
        if fraction >= 1.0 or now - self._last_progress >= PROGRESS_INTERVAL:
            self._last_progress = now
            self.signals._progress_raw.emit(float(fraction), str(message))

    def run(self) -> None:  # noqa: D401 - Qt override
        self.state = "running"
        self.signals.started.emit()
        kwargs = dict(self.kwargs)
        if self.pass_progress:
            kwargs["progress"] = self._report
        if self.pass_cancel:
            kwargs["cancel"] = self._cancel_event.is_set
        try:
            if self.is_cancelled:
                raise OperationCancelled()
            result = self.fn(*self.args, **kwargs)
        except OperationCancelled:
            self.signals._done.emit("aborted", None)
        except BaseException as error:  # noqa: BLE001 - every failure must reach the GUI
            self.details = traceback.format_exc()
            error.__buildscan_details__ = self.details  # type: ignore[attr-defined]
            self.signals._done.emit("errored", error)
        else:
            self.signals._done.emit("returned", result)


class WorkerPool(QObject):
    """Starts workers on a thread pool and keeps them alive until they finish.

    ``busy_changed`` fires when the number of running (non-preview) jobs goes
    from zero to one or back. Methods run on the GUI thread.
    """

    busy_changed = Signal(bool)

    def __init__(self, parent: QObject | None = None, pool: QThreadPool | None = None) -> None:
        super().__init__(parent)
        self.pool = pool or QThreadPool.globalInstance()
        self._running: set[Worker] = set()
        self._tracked: set[Worker] = set()

    @property
    def running(self) -> list[Worker]:
        return [w for w in self._running if not w.is_done]

    @property
    def busy(self) -> bool:
        return bool(self._tracked)

    def start(self, worker: Worker, *, track: bool = True) -> Worker:
        """Run ``worker``; ``track=False`` for background previews that do not make the UI busy."""
        was_busy = self.busy
        self._running.add(worker)
        if track:
            self._tracked.add(worker)
        worker.signals.finished.connect(lambda w=worker: self._on_finished(w))
        self.pool.start(worker)
        if self.busy != was_busy:
            self.busy_changed.emit(self.busy)
        return worker

    def _on_finished(self, worker: Worker) -> None:
        was_busy = self.busy
        self._running.discard(worker)
        self._tracked.discard(worker)
        if self.busy != was_busy:
            self.busy_changed.emit(self.busy)

    def cancel_all(self, *, tracked_only: bool = False) -> None:
        for worker in list(self._tracked if tracked_only else self._running):
            worker.cancel()

    def wait(self, msecs: int = 10_000) -> bool:
        """Block until the pool's threads are idle (shutdown and tests)."""
        return self.pool.waitForDone(msecs)
