"""NeRF branch (paper §III-C): spherical features, positional encoding, density fields, ray samplers,
depth rendering and multi-camera occupancy proposals."""

from hybridocc.model.nerf.branch import NerfBranch, NerfLevelOutput
from hybridocc.model.nerf.loss import NerfLoss
from hybridocc.model.nerf.ray_samplers import SAMPLERS, RayBatch, RaySamples
from hybridocc.model.nerf.encoding import PositionalEncoding
from hybridocc.model.nerf.fields import GaussianHead, ResnetField, ResnetMLP, TinyField, TinyMLP
from hybridocc.model.nerf.render import density_to_occupancy, render_depth
from hybridocc.model.nerf.sampling import (
    HierarchicalSampler,
    OccupancyAwareSampler,
    ProbabilisticSampler,
    UniformSampler,
    closest_mean_distance,
    lookup_occupancy,
    occupancy_aware_indices,
    sample_pdf,
    strata_intervals,
    uniform_depths,
)
from hybridocc.model.nerf.spherical import SphereGeometry, SphericalFeatures

__all__ = [
    "NerfBranch", "NerfLevelOutput", "NerfLoss", "SAMPLERS", "RayBatch", "RaySamples", "PositionalEncoding", "GaussianHead", "ResnetField", "ResnetMLP", "TinyField",
    "TinyMLP", "density_to_occupancy", "render_depth", "HierarchicalSampler", "OccupancyAwareSampler",
    "ProbabilisticSampler", "UniformSampler", "closest_mean_distance", "lookup_occupancy", "occupancy_aware_indices",
    "sample_pdf", "strata_intervals", "uniform_depths", "SphereGeometry", "SphericalFeatures",
]
