"""Run every benchmark script (each prints its own ratios)."""

import subprocess
import sys
from pathlib import Path

here = Path(__file__).resolve().parent
for script in ("bench_ops.py", "bench_model.py"):
    print(f"== {script}", flush=True)
    subprocess.run([sys.executable, str(here / script), *sys.argv[1:]], check=False)
