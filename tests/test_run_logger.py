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


def test_learning_curves_from_a_run_folder(tmp_path):
    """`dvlo viz training RUN --curves`: a PNG of validation RPE and t_rel over pairs seen and training hours."""
    import json

    import numpy as np
    from PIL import Image

    from dvlo.viz.training_plots import plot_learning_curves

    def green_pixels(run, with_rpe: bool) -> int:
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"train": {"batch_size": 8}}))
        log = RunLogger(run, fields=["pairs_per_s", "val_t_rel", "val_rpe_t"])
        for step in range(10, 110, 10):
            log.log(step, {"pairs_per_s": 8.0})
            if step % 50 == 0:
                log.log(step, {"val_t_rel": 20.0 - step / 10, "val_rpe_t": 0.3 - step / 1000 if with_rpe else None})
        log.close()
        plot_learning_curves([run], run / "curves.png")
        png = np.asarray(Image.open(run / "curves.png").convert("RGB")).astype(int)
        assert png.shape[0] > 300 and png.shape[1] > 800
        return int(((png[..., 1] > 100) & (png[..., 0] < 80) & (png[..., 2] < 80)).sum())  # tab:green

    # the green RPE curve (and its markers) beyond the green axis label both plots have
    assert green_pixels(tmp_path / "a", True) > green_pixels(tmp_path / "b", False) + 200


def test_learning_curves_compare_runs_in_their_own_colours(tmp_path):
    """`dvlo viz training A B --curves`: each run in its own colour, and a DDP run's pairs counted over the
    processes its config.json records (its curve reaches twice as far along the pairs axis)."""
    import json

    import numpy as np
    from PIL import Image

    from dvlo.viz.training_plots import _validation_curve, plot_learning_curves

    for name in ("a", "b"):
        run = tmp_path / name
        run.mkdir()
        processes = {"processes": 2} if name == "b" else {}  # a: a folder from before the field, one process
        (run / "config.json").write_text(json.dumps({"train": {"batch_size": 8}, **processes}))
        log = RunLogger(run, fields=["pairs_per_s", "val_t_rel", "val_rpe_t"])
        for step in range(10, 110, 10):
            log.log(step, {"pairs_per_s": 8.0})
            if step % 50 == 0:
                log.log(step, {"val_t_rel": 20.0 - step / 10, "val_rpe_t": 0.3 - step / 1000})
        log.close()
    assert _validation_curve(tmp_path / "a")[1]["kpairs"] == [0.4, 0.8]
    assert _validation_curve(tmp_path / "b")[1]["kpairs"] == [0.8, 1.6]
    assert np.allclose(_validation_curve(tmp_path / "b")[1]["hours"], [100 / 3600, 200 / 3600])  # 16 a step at 8/s
    assert _validation_curve(tmp_path / "a", processes=2)[1]["kpairs"] == [0.8, 1.6]  # --processes overrides

    plot_learning_curves([tmp_path / "a", tmp_path / "b"], tmp_path / "both.png")
    png = np.asarray(Image.open(tmp_path / "both.png").convert("RGB")).astype(int)
    blue = (abs(png - [31, 119, 180]).sum(-1) < 30).sum()  # matplotlib's C0
    orange = (abs(png - [255, 127, 14]).sum(-1) < 30).sum()  # C1
    assert blue > 200 and orange > 200
