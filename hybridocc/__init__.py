"""HybridOcc: NeRF-enhanced Transformer multi-camera 3D occupancy prediction, in plain PyTorch."""

__version__ = "0.1.0"
