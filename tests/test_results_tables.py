"""README.md's result tables (and MODEL_CARD.md's held-out table) are what scripts/results_tables.py makes of the
raw outputs committed under docs/results/ and training/ablations/: a number edited by hand in a document, or a raw
file changed without the documents, fails here. `python scripts/results_tables.py --write` brings them back."""

from __future__ import annotations

import re

import pytest

from conftest import REPO, load_script

rt = load_script("results_tables")
README = (REPO / "README.md").read_text()
MODEL_CARD = (REPO / "MODEL_CARD.md").read_text()


@pytest.mark.parametrize("name", list(rt.TABLES))
def test_readme_table_is_the_raw_outputs(name):
    blocks = rt.blocks(README)
    assert name in blocks, f"README.md has no <!-- results:{name} --> block"
    assert blocks[name] == rt.render(name), (
        f"README.md's {name!r} table differs from scripts/results_tables.py's (run it with --write)")


def test_readme_has_every_table_once_in_the_scripts_order():
    names = re.findall(r"^<!-- results:([a-z0-9-]+) -->$", README, re.MULTILINE)
    assert names == list(rt.TABLES)
    assert len(re.findall(r"^<!-- /results:", README, re.MULTILINE)) == len(names)


def test_model_card_has_the_one_held_out_table():
    blocks = rt.blocks(MODEL_CARD)
    assert list(blocks) == ["odometry"]
    assert blocks["odometry"] == rt.render("odometry")


def test_check_mode_agrees(capsys):
    assert rt.main(["--check"]) == 0


def test_an_edited_number_is_caught():
    """One digit changed by hand in a table is a difference (the test above would fail on it)."""
    body = rt.blocks(README)["odometry"]
    first = re.search(r"\d+\.\d+", body)
    digit = first.group()[-1]
    edited = body[: first.end() - 1] + str((int(digit) + 1) % 10) + body[first.end():]
    text = README.replace(body, edited, 1)
    assert rt.blocks(text)["odometry"] != rt.render("odometry")
    assert rt.rewrite(text) == rt.rewrite(README)  # --write puts the raw output's number back
