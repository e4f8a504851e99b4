"""A damaged design model gives a dialog naming the problem; the window and its work survive."""

from __future__ import annotations

import re

import pytest

from tests.processing.test_models import write_test_ifc
from tests.widgets.conftest import wait_idle


@pytest.fixture(scope="module")
def ifc_text(tmp_path_factory) -> str:
    return write_test_ifc(tmp_path_factory.mktemp("ifc") / "site.ifc").read_text()


def _self_referring(text: str) -> str:
    # The placement crashed ifcopenshell's geometry iterator, and with it the whole window.
    placement = re.search(r"#(\d+)=IFCLOCALPLACEMENT\(\$,", text)[1]
    return text.replace(
        f"#{placement}=IFCLOCALPLACEMENT($,", f"#{placement}=IFCLOCALPLACEMENT(#{placement},"
    )


@pytest.mark.parametrize(
    ("name", "damage", "fragment"),
    [
        ("looped.ifc", _self_referring, "refers to itself"),
        (
            "holed.ply",
            lambda _: (
                "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\n"
                "property double y\nproperty double z\nelement face 1\n"
                "property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
            ),
            "face 0 has vertex index 7",
        ),
    ],
)
def test_a_damaged_model_shows_an_error_and_loads_nothing(
    qtbot, window, tmp_path, ifc_text, name, damage, fragment
):
    good = write_test_ifc(tmp_path / "good.ifc")
    with qtbot.waitSignal(window.controller.design_model_loaded, timeout=60_000):
        window.controller.load_design_model(good)
    wait_idle(qtbot, window)
    model = window.state.design_model
    assert model is not None and window.last_error is None

    bad = tmp_path / name
    bad.write_text(damage(ifc_text))
    window.controller.load_design_model(bad)
    qtbot.waitUntil(lambda: window.last_error is not None, timeout=60_000)
    wait_idle(qtbot, window)
    title, message = window.last_error
    assert name in message and fragment in message, message
    assert window.state.design_model is model  # the good model stays
    assert window.isVisible()
