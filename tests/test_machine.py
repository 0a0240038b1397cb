"""Process settings the `dvlo` command applies at start (dvlo.machine)."""

import subprocess
import sys


def _run(code: str, env_extra: dict | None = None) -> str:
    import os

    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout


# A fresh interpreter each: the mode is per thread and process-wide, and this test process may have set it.
CLI_THEN_DENORMAL = (
    "import torch\n"
    "from dvlo.cli import main\n"
    "try:\n"
    "    main(['evaluate', '--gt', 'missing.txt', '--est', 'missing.txt', '--out', 'unused'])\n"
    "except SystemExit:\n"
    "    pass\n"
    "torch.set_num_threads(2)\n"
    "x = torch.full((100_000,), 1e-39)\n"  # denormal
    "print(float((x * 1.0).abs().max()))\n"  # 2 threads: the intra-op workers too
)


def test_dvlo_command_flushes_denormals():
    assert float(_run(CLI_THEN_DENORMAL).strip()) == 0.0


def test_flushing_can_be_turned_off():
    assert float(_run(CLI_THEN_DENORMAL, {"DVLO_FLUSH_DENORMALS": "0"}).strip()) > 0.0
