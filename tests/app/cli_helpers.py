"""Running the command line in-process from tests: exit code, stdout, stderr, one JSON object."""

from __future__ import annotations

import json

from app import cli


def run(capsys, *args) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def run_json(capsys, *args) -> dict:
    code, out, err = run(capsys, *args, "--json")
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    return json.loads(lines[0])


def assert_one_line_error(code: int, err: str, *fragments: str) -> None:
    """Exit 2 with exactly one line on stderr, no traceback, naming every fragment."""
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
