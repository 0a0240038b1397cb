"""Denormal floats are flushed while the network runs, and only then (dvlo.machine.denormals_flushed)."""

import os
import subprocess
import sys

import pytest

# A fresh interpreter each: the mode is per thread and outlives a test.
PROBE = """
import numpy as np, torch
from dvlo.data.calib import Calib
from dvlo.model import DVLO, DVLOConfig
from dvlo.odometry import Odometry

def denormal_product() -> float:  # 0.0 where denormals are flushed
    return float(torch.tensor([1e-39]) * 1.0)

torch.manual_seed(0)
model = DVLO(DVLOConfig.small(modality="lidar-only"))
seen = []
encode = model.encode
model.encode = lambda batch: (seen.append(denormal_product()), encode(batch))[1]
K = np.array([[350.0, 0, 310], [0, 350.0, 94], [0, 0, 1]])
T = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
odo = Odometry(model, Calib.single_camera(K, T))
scan = np.random.default_rng(0).uniform(-20, 20, (4000, 3)).astype(np.float32)
odo.step(scan)
print(seen[0], denormal_product())
"""


@pytest.mark.parametrize("env, inside", [({}, 0.0), ({"DVLO_FLUSH_DENORMALS": "0"}, None)])
def test_odometry_step_flushes_denormals_inside_only(env, inside):
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True,
                         env={**os.environ, **env}).stdout.split()
    during, after = map(float, out)
    assert after > 0.0  # outside the step IEEE arithmetic again (scipy relies on it)
    assert (during == 0.0) if inside == 0.0 else during > 0.0


def test_simulator_builds_the_road_that_crashed_under_flushed_denormals(tmp_path):
    """Flushing for the whole `dvlo` process made scipy's cKDTree segfault on this seed's road (2026-12-18)."""
    done = subprocess.run([sys.executable, "-m", "dvlo", "simulate", "--out", str(tmp_path), "--sequences", "54",
                           "--frames", "2", "--seed", "4005", "--preset", "highway", "--workers", "1"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
