"""BuildScan entry point: ``python main.py [FILE ...]`` or ``python main.py COMMAND ...``.

Without a command it opens the window (on the files given: scans, a tile store
folder, a ``.copc.laz`` file, which the last two stream by level of detail); the
subcommands (``info``, ``preprocess``, ``planes``, ``compare``) run headless. See
:mod:`app.cli`. Installed, the same entry point is the ``buildscan`` command.
"""

from __future__ import annotations

import sys


def open_window(paths: list[str]) -> int:
    """Open the window on ``paths`` (files or tile store folders); the only place the
    command line reaches Qt."""
    from app.gui import run_gui

    return int(run_gui(paths) or 0)


def main() -> int:
    """Run BuildScan with ``sys.argv`` and return its exit status."""
    from app.cli import main as cli_main

    # No argv: the command line knows it owns the process (its signals, its exit).
    return cli_main(open_window=open_window)


if __name__ == "__main__":
    sys.exit(main())
