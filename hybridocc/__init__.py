"""HybridOcc: NeRF-enhanced Transformer multi-camera 3D occupancy prediction, in plain PyTorch."""

import os as _os

# With OpenMP's default spin-waiting, 2-thread CPU ops run 10-30x slower whenever the other core is busy
# (measured here, see benchmarks/bench_ops.py). Passive waiting costs nothing when the machine is idle.
# Only effective if torch has not been imported yet; users can still set their own value.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# Transparent huge pages for torch's CPU tensors of >= 2 MiB (madvise): without them every fresh activation
# is faulted in 4 KiB at a time. Measured on the 2-core VM (nuScenes R101-DCN + FPN, 6 x 928x1600, fp32,
# second forward of a process): 13.3 M minor page faults and 50-53 s -> 0.2 M and 31 s, same peak RSS.
# Read by torch once, at its first allocation: only effective if torch has not allocated yet (the Makefile
# exports it too); THP_MEM_ALLOC_ENABLE=0 turns it off. Linux with THP only.
if _os.path.exists("/sys/kernel/mm/transparent_hugepage/enabled"):
    _os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

__version__ = "0.1.0"
