"""Visualisation: PNG panels (BEV semantic maps, cameras, depth, sparse queries, curves) and a
self-contained offline HTML/WebGL voxel viewer. Imported by nobody in the core (cli and engine only)."""

from hybridocc.viz.colors import IGNORE_COLOR, IGNORE_INDEX, colorize, palette
from hybridocc.viz.panels import (
    bev_semantic_map,
    bev_to_image,
    save_bev_comparison,
    save_camera_grid,
    save_depth_comparison,
    save_learning_curve,
    save_scene_panel,
    save_sparse_queries,
)
from hybridocc.viz.viewer import viz_main, write_html_viewer

__all__ = [
    "IGNORE_COLOR", "IGNORE_INDEX", "colorize", "palette", "bev_semantic_map", "bev_to_image",
    "save_bev_comparison", "save_camera_grid", "save_depth_comparison", "save_learning_curve",
    "save_scene_panel", "save_sparse_queries", "viz_main", "write_html_viewer",
]
