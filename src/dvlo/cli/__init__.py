"""The `dvlo` command. Each subcommand lives in its own module and registers itself on `app`.

Command modules import heavy libraries (torch, matplotlib) inside the command, so `dvlo --help` stays fast.
"""

from __future__ import annotations

import os
import sys
from typing import NoReturn

import typer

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
from dvlo.cli import convert_bag as _convert_bag  # noqa: E402,F401
from dvlo.cli import odometry as _odometry  # noqa: E402,F401
from dvlo.cli import train as _train  # noqa: E402,F401
from dvlo.cli import demo as _demo  # noqa: E402,F401


def _fail(message: str, code: int = 2) -> NoReturn:
    print(message, file=sys.stderr)
    sys.exit(code)


def main(argv: list[str] | None = None) -> None:
    """Entry point: bad input and usage errors (an unknown option, a bad value) become one line on stderr, exit 2;
    any other error one line, exit 1, with the traceback only under `dvlo --debug ...` or DVLO_DEBUG=1.

    Click would print a usage block, a hint and the error on three lines; here the line names the command and says
    where the help is. `dvlo` alone still prints the help. Only typer's public names are used: typer 0.29 carries
    its own copy of click, whose errors (usage, bad parameter, a bare `dvlo`) all derive from
    `typer.TyperException` (pyproject pins the tested typer range).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("DVLO_DEBUG", "0") == "1"
    if args[:1] == ["--debug"]:
        debug, args = True, args[1:]
    try:
        code = app(args=args, prog_name="dvlo", standalone_mode=False)
    except DvloInputError as e:
        _fail(f"dvlo: error: {e}")
    except typer.Abort:  # Ctrl-D at a prompt
        _fail("Aborted!", 1)
    except typer.TyperException as e:
        ctx = getattr(e, "ctx", None)  # usage errors name their command
        if type(e).__name__ == "NoArgsIsHelpError":  # a bare `dvlo` (click >= 8.2): the help, as before
            e.show()
            sys.exit(e.exit_code)
        if ctx is not None:
            _fail(f"{ctx.command_path}: error: {e.format_message()} ('{ctx.command_path} --help' lists the options)",
                  e.exit_code)
        _fail(f"dvlo: error: {e.format_message()}", getattr(e, "exit_code", 1))
    except Exception as e:  # a bug or an unforeseen fault: one line, the traceback on request
        if debug:
            raise
        _fail(f"dvlo: internal error: {type(e).__name__}: {e} (run `dvlo --debug ...` or set DVLO_DEBUG=1 for the "
              "traceback)", 1)
    # Exit as standalone typer does, 0 on success: callers (tests, torchrun workers) see a SystemExit either way.
    # Outside standalone mode typer.Exit(code) and Ctrl-C (130) come back as the return value.
    sys.exit(code if isinstance(code, int) else 0)
