"""The run log of a resumed run keeps the columns it started with, whatever a later version logs."""

import csv

from dvlo.train.logger import RunLogger


def test_resumed_run_keeps_its_csv_columns(tmp_path):
    old = RunLogger(tmp_path, fields=["loss"])
    old.log(10, {"loss": 1.0})
    old.log(20, {"loss": 0.9})
    old.close()
    new = RunLogger(tmp_path, fields=["loss", "val_rpe_t"])  # a version that logs one more value
    new.resume_at(10)  # the state was saved after step 10: step 20 is dropped and repeated
    new.log(20, {"loss": 0.8, "val_rpe_t": 0.1})
    new.close()
    with (tmp_path / "log.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows == [["step", "loss"], ["10", "1.0"], ["20", "0.8"]]
