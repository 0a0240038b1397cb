"""The CLI's last resort: an error nobody foresaw is one line and exit 1, the traceback only on request."""

from __future__ import annotations

import pytest
import typer
from conftest import assert_one_line_exit

import dvlo.metrics.report as report


def _boom(*args, **kwargs):
    raise RuntimeError("something nobody foresaw")


ARGS = ("evaluate", "--gt", "a.txt", "--est", "b.txt", "--out", "unused")


def test_unexpected_error_is_one_line_and_exit_1(run_cli, monkeypatch):
    monkeypatch.delenv("DVLO_DEBUG", raising=False)
    monkeypatch.setattr(report, "load_pairs", _boom)
    r = run_cli(*ARGS)
    assert_one_line_exit(r, 1, "dvlo: internal error: RuntimeError: something nobody foresaw", "--debug")


@pytest.mark.parametrize("how", ["flag", "env"])
def test_debug_shows_the_traceback(run_cli, monkeypatch, how):
    monkeypatch.setattr(report, "load_pairs", _boom)
    if how == "env":
        monkeypatch.setenv("DVLO_DEBUG", "1")
    with pytest.raises(RuntimeError, match="nobody foresaw"):  # raised on: Python prints the traceback, exit 1
        run_cli(*(("--debug",) if how == "flag" else ()), *ARGS)


def test_abort_is_one_line(run_cli, monkeypatch):
    def abort(*args, **kwargs):
        raise typer.Abort()

    monkeypatch.setattr(report, "load_pairs", abort)
    assert_one_line_exit(run_cli(*ARGS), 1, "Aborted!")
