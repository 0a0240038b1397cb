"""The `dvlo` command. Each subcommand lives in its own module and registers itself on `app`.

Command modules import heavy libraries (torch, matplotlib) inside the command, so `dvlo --help` stays fast.
"""

from __future__ import annotations

import sys

from dvlo.cli.app import app
from dvlo.errors import DvloInputError

# Subcommands: importing a module registers its commands on `app`.
from dvlo.cli import inspect as _inspect  # noqa: E402,F401
from dvlo.cli import benchmark as _benchmark  # noqa: E402,F401
from dvlo.cli import viz as _viz  # noqa: E402,F401
from dvlo.cli import simulate as _simulate  # noqa: E402,F401
from dvlo.cli import flow as _flow  # noqa: E402,F401
from dvlo.cli import evaluate as _evaluate  # noqa: E402,F401
from dvlo.cli import convert_raw as _convert_raw  # noqa: E402,F401
from dvlo.cli import odometry as _odometry  # noqa: E402,F401
from dvlo.cli import train as _train  # noqa: E402,F401
from dvlo.cli import demo as _demo  # noqa: E402,F401


def main(argv: list[str] | None = None) -> None:
    """Entry point: typer handles usage errors itself (exit 2); bad input becomes one line on stderr, exit 2."""
    try:
        app(args=argv, prog_name="dvlo")
    except DvloInputError as e:
        print(f"dvlo: error: {e}", file=sys.stderr)
        sys.exit(2)
