"""Import layering: the metrics are plain numpy, so evaluating a trajectory never pulls in plotting."""

import subprocess
import sys


def test_metrics_import_no_plotting():
    # A fresh interpreter: this test process has long since imported matplotlib through other tests.
    code = ("import sys, dvlo.metrics, dvlo.metrics.report; "
            "print(sorted(m for m in sys.modules if m.startswith(('dvlo.viz', 'matplotlib'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
