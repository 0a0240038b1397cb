"""scripts/recipe_table.py: every run folder's recipe, budget and validation, read from its config.json and log.csv."""

from __future__ import annotations

import json

from conftest import load_script

rt = load_script("recipe_table")


def _run(folder, lr, rows, init=None, processes=None):
    folder.mkdir(parents=True)
    train = {"batch_size": 8, "train": ["00", "01"], "val": ["07"], "init": init,
             "augment": {"enabled": False}, "pairing": {"max_gap": 2, "reverse_probability": 0.25},
             "optim": {"lr": lr, "lr_decay": 0.7, "lr_step_epochs": 4}, "match": {"weight": 0.0}}
    recorded = {} if processes is None else {"processes": processes}  # None: a folder from before the field
    (folder / "config.json").write_text(json.dumps({"train": train, "model": {}, **recorded}))
    header = "step,epoch,pairs_per_s,val_t_rel,val_rpe_t,val_rpe_r"
    (folder / "log.csv").write_text("\n".join([header] + [",".join(map(str, r)) for r in rows]) + "\n")


def test_budget_and_best_epochs_from_the_log(tmp_path):
    # 1000 steps of 8 pairs at 2 pairs/s, then 1000 more at 4: 4000 + 2000 s. Epoch 1 has the lower t_rel, epoch 2
    # the lower pooled RPE.
    _run(tmp_path / "10-later", 1e-4, [(1000, 0, 2.0, "", "", ""), (1000, 1, "", 5.0, 0.2, 0.1),
                                        (2000, 1, 4.0, "", "", ""), (2000, 2, "", 6.0, 0.1, 0.1)], init="a/last.pt")
    _run(tmp_path / "2-first", 2e-4, [(50, 0, 8.0, 9.0, "", "")])
    _run(tmp_path / "experiments" / "probe", 2e-4, [(10, 0, 8.0, "", "", "")])
    rows = rt.table(tmp_path)[2:]
    assert [r.split(" | ")[0] for r in rows] == ["| `2-first`", "| `10-later`", "| `experiments/probe`"]
    later = rows[1].split(" | ")
    assert later[1] == "last.pt" and "gap ≤2, reversed 0.25" in later[2] and "lr 0.0001" in later[2]
    assert later[3:6] == ["2000", "16,000", "1.7"]
    assert later[7] == "5.00 (1)" and later[8] == "0.100 / 0.100 (2) |"
    assert rows[0].split(" | ")[8] == "- |"  # no RPE logged before run 20


def test_a_ddp_runs_pairs_count_every_process(tmp_path):
    # 1000 steps of two processes of 8 pairs, at 16 pairs/s: 16,000 pairs in 1000 s
    _run(tmp_path / "22-ddp", 1e-4, [(1000, 0, 16.0, "", "", ""), (1000, 1, "", 5.0, 0.2, 0.1)], processes=2)
    row = rt.table(tmp_path)[2].split(" | ")
    assert row[3:6] == ["1000", "16,000", "0.3"]
    assert "batch 16 (2 processes of 8)" in row[2]
    assert "batch" not in rt.recipe({"augment": {"enabled": False}, "train": ["00"], "batch_size": 8,
                                     "optim": {"lr": 1e-4, "lr_decay": 0.7, "lr_step_epochs": 4}})


def test_the_schedule_is_named():
    base = {"augment": {"enabled": False}, "train": ["00"]}
    step = rt.recipe({**base, "optim": {"lr": 2e-4, "lr_decay": 0.7, "lr_step_epochs": 4}})
    assert step.startswith("lr 0.0002 ×0.7/4 ep, no augmentation")
    cosine = rt.recipe({**base, "optim": {"lr": 5e-5, "lr_min": 1e-6, "lr_decay": 0.7, "lr_step_epochs": 13,
                                          "schedule": "cosine", "warmup_steps": 300, "cosine_steps": 9560}})
    assert cosine.startswith("lr 5e-05 cosine to 1e-06 at step 9560, warm-up 300 steps, no augmentation"), cosine
