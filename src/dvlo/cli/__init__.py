"""The `dvlo` command. Each subcommand lives in its own module and registers itself on `app`.

Command modules import heavy libraries (torch, matplotlib) inside the command, so `dvlo --help` stays fast.
"""

from __future__ import annotations

import sys
from typing import NoReturn

from dvlo.cli.app import app
from dvlo.errors import DvloInputError

try:  # typer 0.2x carries its own copy of click; older typers use the click package
    from typer._click import exceptions as click_errors
except ImportError:  # pragma: no cover - depends on the installed typer
    from click import exceptions as click_errors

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


def _fail(message: str, code: int = 2) -> NoReturn:
    print(message, file=sys.stderr)
    sys.exit(code)


def main(argv: list[str] | None = None) -> None:
    """Entry point: bad input and usage errors (an unknown option, a bad value) become one line on stderr, exit 2.

    Click would print a usage block, a hint and the error on three lines; here the line names the command and says
    where the help is. `dvlo` alone still prints the help.
    """
    try:
        code = app(args=argv, prog_name="dvlo", standalone_mode=False)
    except DvloInputError as e:
        _fail(f"dvlo: error: {e}")
    except getattr(click_errors, "NoArgsIsHelpError", ()) as e:  # click >= 8.2 raises for a bare `dvlo`
        e.show()
        sys.exit(e.exit_code)
    except click_errors.UsageError as e:
        command = e.ctx.command_path if e.ctx is not None else "dvlo"
        _fail(f"{command}: error: {e.format_message()} ('{command} --help' lists the options)", e.exit_code)
    except click_errors.ClickException as e:
        _fail(f"dvlo: error: {e.format_message()}", e.exit_code)
    except click_errors.Abort:  # Ctrl-D at a prompt
        _fail("Aborted!", 1)
    # Exit as standalone typer does, 0 on success: callers (tests, torchrun workers) see a SystemExit either way.
    # Outside standalone mode typer.Exit(code) and Ctrl-C (130) come back as the return value.
    sys.exit(code if isinstance(code, int) else 0)
