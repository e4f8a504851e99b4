"""The worker abstraction: results, errors, progress, and cancellation that never delivers."""

from __future__ import annotations

import threading
import time

import pytest
from PySide6.QtCore import QThreadPool

from app.workers import Worker, WorkerPool
from processing.errors import OperationCancelled, ScanReadError
from processing.progress import check_cancel


def slow_sum(n, *, progress=None, cancel=None, delay=0.01):
    total = 0
    for i in range(n):
        check_cancel(cancel)
        total += i
        progress(i / n, f"step {i}")
        time.sleep(delay)
    return total


@pytest.fixture
def pool(qtbot):
    workers = WorkerPool(pool=QThreadPool())
    yield workers
    workers.cancel_all()
    workers.wait()


def test_a_worker_returns_its_result_on_the_gui_thread(qtbot, pool):
    worker = Worker(slow_sum, 10, delay=0.0)
    seen = {}
    worker.signals.returned.connect(
        lambda value: seen.update(value=value, thread=threading.current_thread())
    )
    with qtbot.waitSignals(
        [worker.signals.started, worker.signals.returned, worker.signals.finished], timeout=5000
    ):
        pool.start(worker)
    assert seen["value"] == 45 and seen["thread"] is threading.main_thread()
    assert worker.state == "returned"


def test_progress_is_reported_and_throttled(qtbot, pool):
    worker = Worker(slow_sum, 30, delay=0.005)
    fractions = []
    worker.signals.progress.connect(lambda f, m: fractions.append(f))
    with qtbot.waitSignal(worker.signals.finished, timeout=5000):
        pool.start(worker)
    assert 1 <= len(fractions) < 30
    assert fractions == sorted(fractions)


def test_errors_are_delivered_with_details(qtbot, pool):
    def fail(*, progress=None, cancel=None):
        raise ScanReadError("/data/scan.laz", "truncated file")

    worker = Worker(fail)
    with qtbot.waitSignal(worker.signals.errored, timeout=5000) as blocker:
        pool.start(worker)
    error = blocker.args[0]
    assert isinstance(error, ScanReadError) and "scan.laz" in str(error)
    assert "Traceback" in worker.details


def test_a_cancelled_job_aborts_and_never_delivers(qtbot, pool):
    worker = Worker(slow_sum, 10_000)
    returned = []
    worker.signals.returned.connect(returned.append)
    busy = []
    pool.busy_changed.connect(busy.append)
    with qtbot.waitSignal(worker.signals.progress, timeout=5000):
        pool.start(worker)
    assert pool.busy and worker in pool.running
    with qtbot.waitSignal(worker.signals.aborted, timeout=5000):
        worker.cancel()
    qtbot.wait(50)
    assert returned == [] and worker.state == "aborted"
    assert busy == [True, False] and not pool.running


def test_a_result_arriving_after_cancel_is_dropped(qtbot, pool):
    release = threading.Event()

    def finishes_anyway(*, progress=None, cancel=None):
        release.wait(5)
        return "late result"  # ignores the flag, like a core step between checks

    worker = Worker(finishes_anyway)
    returned = []
    worker.signals.returned.connect(returned.append)
    pool.start(worker)
    worker.cancel()
    with qtbot.waitSignal(worker.signals.aborted, timeout=5000):
        release.set()
    assert returned == []


def test_untracked_previews_do_not_make_the_pool_busy(qtbot, pool):
    worker = Worker(slow_sum, 5, delay=0.0)
    with (
        qtbot.assertNotEmitted(pool.busy_changed),
        qtbot.waitSignal(worker.signals.finished, timeout=5000),
    ):
        pool.start(worker, track=False)


def test_operation_cancelled_raised_by_the_core_is_an_abort(qtbot, pool):
    def cancelled(*, progress=None, cancel=None):
        raise OperationCancelled()

    worker = Worker(cancelled)
    with qtbot.waitSignal(worker.signals.aborted, timeout=5000):
        pool.start(worker)
