"""Run logs: one CSV row per logged step and the same scalars in TensorBoard."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from dvlo.fileio import write_text_atomic


class RunLogger:
    """Appends to runs/NAME/log.csv (header written once) and runs/NAME/tb/.

    Resume-safe: `resume_at(step)` first drops what a stopped run logged after its last saved state, so the steps
    it repeats appear once (the resumed run's values), in the CSV and in TensorBoard.
    """

    def __init__(self, run_dir: str | Path, fields: list[str], enabled: bool = True):
        self.enabled = enabled
        self.run_dir = Path(run_dir)
        self._tb = None
        self._purge_step: int | None = None
        self.csv_path = self.run_dir / "log.csv"
        self._fields = ["step", *fields]  # fixed up front: training and validation rows share one header

    def resume_at(self, step: int) -> None:
        """The run continues from its state saved after `step`: forget every row logged after it."""
        if not self.enabled:
            return
        self._purge_step = step + 1  # TensorBoard drops the events from this step on when the writer opens
        if not self.csv_path.exists():
            return
        with self.csv_path.open(newline="") as f:
            header, *rows = list(csv.reader(f))
        # A run keeps the columns it started with (a later version may log more: those go to TensorBoard only).
        self._fields = header
        kept = [r for r in rows if r and int(r[0]) <= step]
        if len(kept) < len(rows):
            buf = io.StringIO()
            csv.writer(buf).writerows([header, *kept])
            write_text_atomic(self.csv_path, buf.getvalue())

    def log(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=self._purge_step)
        for k, v in values.items():
            if v is not None:
                self._tb.add_scalar(k, v, step)
        row = {"step": step, **values}
        if not self.csv_path.exists():
            self.run_dir.mkdir(parents=True, exist_ok=True)
            with self.csv_path.open("w", newline="") as f:
                csv.writer(f).writerow(self._fields)
        with self.csv_path.open("a", newline="") as f:
            csv.writer(f).writerow(["" if row.get(k) is None else row.get(k) for k in self._fields])
        self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def training_hours(rows: list[dict], pairs_per_step: int) -> list[float]:
    """A run's log.csv rows (as `csv.DictReader` reads them) -> the hours of training up to each row: each logged
    pairs/s covers the steps since the one logged before it, so validation passes are not counted."""
    hours, last, clock = [], 0, 0.0
    for r in rows:
        step = int(float(r["step"]))
        if r.get("pairs_per_s"):
            clock += (step - last) * pairs_per_step / float(r["pairs_per_s"]) / 3600.0
            last = step
        hours.append(clock)
    return hours

