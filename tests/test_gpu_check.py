"""The prepared GPU check (benchmarks/gpu_check.py) runs its three steps and writes its JSON; here on the CPU in
its smoke mode, so that the day a GPU is lent the script is known to work."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # a minute of CPU: a tiny simulation, a 3-frame latency run and a 3-step training run
def test_gpu_check_smoke_on_cpu(tmp_path):
    done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu_check.py"), "--device", "cpu", "--smoke",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    r = json.loads((tmp_path / "gpu_check.json").read_text())
    assert r["failed"] == [] and r["device"] == "cpu"
    assert "skipped" in r["agreement"]["summary"] or "passed" in r["agreement"]["summary"]
    rows = r["latency"]["result"]["rows"]
    assert any(name.startswith("DVLO cluster") for name in rows) and "KISS-ICP (default config)" in rows
    assert all(row["median_ms"] > 0 for row in rows.values())
    assert len(r["train"]["pairs_per_s"]) == 3 and r["train"]["pairs_per_s_median"] > 0
