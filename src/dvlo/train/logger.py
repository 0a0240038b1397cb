"""Run logs: one CSV row per logged step and the same scalars in TensorBoard."""

from __future__ import annotations

import csv
from pathlib import Path


class RunLogger:
    """Appends to runs/NAME/log.csv (header written once) and runs/NAME/tb/. Resume-safe: it only appends."""

    def __init__(self, run_dir: str | Path, fields: list[str], enabled: bool = True):
        self.enabled = enabled
        self.run_dir = Path(run_dir)
        self._tb = None
        self.csv_path = self.run_dir / "log.csv"
        self._fields = ["step", *fields]  # fixed up front: training and validation rows share one header

    def log(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir / "tb"))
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
