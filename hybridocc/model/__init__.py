"""HybridOcc model parts: image backbone + FPN, voxel transformer, NeRF branch, heads (DESIGN.md §3)."""
