"""Shared test set-up: display selection and the real scans in ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("BUILDSCAN_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.hookimpl(trylast=True)
def pytest_configure(config: pytest.Config) -> None:
    # pytest-xvfb has started Xvfb by now if it could; without any X server the
    # Qt tests run on the offscreen platform and the viewport renders off screen.
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")


@pytest.fixture(autouse=True)
def own_input_files():
    """Each test's reads are its own: files read by earlier tests never block its outputs."""
    from processing.atomic import input_scope

    with input_scope():
        yield


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real scans; skips the test with a reason when it is absent."""
    if not (SHARED_DATA / "MANIFEST.md").is_file():
        pytest.skip(f"real scans not available: {SHARED_DATA} is missing (see shared/README.md)")
    return SHARED_DATA
