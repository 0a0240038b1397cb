"""Every `dvlo` command's --help, checked against the command itself: each of its options and arguments is listed,
and its epilog's examples use only options that the command they run really has."""

from __future__ import annotations

import re

import pytest
import typer.main

from dvlo.cli import app


def leaf_commands(group, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], object]:
    """{("viz", "training"): click command, ...} for every runnable command under `group`."""
    out = {}
    for name, cmd in getattr(group, "commands", {}).items():
        if getattr(cmd, "commands", None):
            out |= leaf_commands(cmd, path + (name,))
        else:
            out[path + (name,)] = cmd
    return out


ROOT = typer.main.get_command(app)
COMMANDS = leaf_commands(ROOT)


def option_names(cmd) -> set[str]:
    """Every spelling of every option, both sides of a --x/--no-x flag included."""
    return {o for p in cmd.params if p.param_type_name == "option" for o in (*p.opts, *p.secondary_opts)}


def mentions(text: str, word: str) -> bool:
    return re.search(rf"(?<![\w-]){re.escape(word)}(?![\w-])", text) is not None


def test_the_walk_finds_every_command():
    # Written out so that a command that stops registering (or a group that the walk misses) fails here.
    assert {" ".join(p) for p in COMMANDS} == {
        "inspect", "benchmark", "simulate", "evaluate", "convert-raw", "convert-bag", "odometry", "train", "demo",
        "viz clusters", "viz training", "flow evaluate", "flow train", "flow plot",
    }


@pytest.mark.parametrize("path", list(COMMANDS), ids=" ".join)
def test_help_lists_every_option_and_argument(path, run_cli):
    cmd = COMMANDS[path]
    r = run_cli(*path, "--help")
    assert r.code == 0, r.err
    assert r.out.startswith(f"Usage: dvlo {' '.join(path)} "), r.out[:200]
    # Only the part above the epilog counts: an option that its example mentions may still be missing from the list.
    epilog = re.search(r"^\s*Examples?:", r.out, re.MULTILINE)
    assert epilog is not None, "no example in the help"  # every command's epilog shows it run
    listed = r.out[: epilog.start()]
    for p in cmd.params:
        if p.param_type_name == "option":
            for opt in (*p.opts, *p.secondary_opts):
                assert mentions(listed, opt), f"dvlo {' '.join(path)} --help does not list {opt}"
        else:  # an argument: named in the usage line and described
            assert p.name.lower() in listed.lower(), f"dvlo {' '.join(path)} --help does not name argument {p.name}"


def example_invocations(epilog: str) -> list[list[str]]:
    """Each `dvlo ...` in an epilog, as its tokens up to the next `dvlo` or the end of its line (a line ending in a
    backslash goes on), prose and punctuation trimmed."""
    out = []
    for line in epilog.replace("\\\n", " ").splitlines():
        parts = re.split(r"(?<![\w/-])dvlo\s", line)[1:]
        out += [[t.strip("()`,;'\"") for t in part.split()] for part in parts]
    return out


@pytest.mark.parametrize("path", list(COMMANDS), ids=" ".join)
def test_epilog_examples_use_real_options(path):
    invocations = example_invocations(COMMANDS[path].epilog or "")
    assert invocations, "no `dvlo ...` example in the epilog"
    for tokens in invocations:
        cmd, used = ROOT, []
        while tokens and getattr(cmd, "commands", None) and tokens[0] in cmd.commands:
            used.append(tokens[0])
            cmd = cmd.commands[tokens.pop(0)]
        assert not getattr(cmd, "commands", None), f"example runs the group {used}, not a command"
        unknown = [t for t in tokens if t.startswith("--") and t.split("=")[0] not in option_names(cmd)]
        assert not unknown, f"example `dvlo {' '.join(used)}` uses options it does not have: {unknown}"
