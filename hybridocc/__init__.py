"""HybridOcc: NeRF-enhanced Transformer multi-camera 3D occupancy prediction, in plain PyTorch."""

import os as _os

# With OpenMP's default spin-waiting, 2-thread CPU ops run 10-30x slower whenever the other core is busy
# (measured here, see benchmarks/bench_ops.py). Passive waiting costs nothing when the machine is idle.
# Only effective if torch has not been imported yet; users can still set their own value.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
