"""The NeRF branch (paper §III-C, DESIGN.md §3), an ``ImplicitBranch``: per level l (V2..V4) and per
camera, a density field on [spherical image feature, PE(camera-frame point)] that is

- trained by rendering depth along rays through LiDAR pixels (``forward_level`` returns rendered and
  target depths) and by BCE on occupancy at sampled voxel centres (it returns the densities there and
  their 0/1 targets); ``NerfLoss`` turns them into the level's loss terms, and
- queried at voxel centres of the level, fused over cameras by max, to propose occupied voxels
  (``propose``): at every voxel (``candidates="all"``, the paper) or only at the children of coarse
  voxels that the coarser level gives some occupancy, dilated (``candidates="coarse"``, see
  ``candidate_mask``); with ``skip_explicit`` never at the voxels the coarse level already put in the
  query set (``OccupancyGuide.explicit``), where an implicit proposal cannot add a query.

``forward(level, features, views, grid, guide, targets)`` does both and returns a ``BranchOutput``
(occupancy proposal, loss, ``NerfLevelOutput`` diagnostics).

Geometry. Rays live in the camera frame: origin 0, direction K^-1 [u, v, 1] (``pixel_rays`` on
cam2img), so a sample's t is its camera z-depth, and the rendered value is z = t. The densities are
per metre along the ray: rendering uses the distances t * |direction| for the alphas (SceneRF does
the same, anchors §3.7), which keeps sigma consistent with the voxel occupancy 1 - exp(-sigma * s_l).
The same rays in the grid frame (``pixel_rays`` on cam2img @ grid2cam) look up the guide volume.
Grid-frame voxel centres go to each camera's frame with grid2cam (``geometry.transform_points``).

Voxel size s_l in 1 - exp(-sigma * s_l): the mean of the three edge lengths (all three datasets have
cubic voxels, where it is simply the edge).

Switches (DESIGN_NOTES "NeRF branch"): ``intervals`` (render_depth's delta convention, the
paper's "previous" by default); ``pe_scale`` (1 = SceneRF's PE on metric camera-frame coordinates,
None = divided by far); ``calibrate`` (log-odds prior shift of the proposal occupancy from the 50/50
BCE sample to the level's true occupied fraction, tracked as persistent buffers); ``sphere_unet`` (a
small U-Net over each level's sphere maps that fills the margins beyond the image). Voxels beyond
``far`` (camera z-depth) are never proposed by a camera: the field was never trained there.
``candidates``: where ``propose`` evaluates the field, "all" or "coarse" (``candidate_mask``);
``skip_explicit``: not at O_exp either; ``proposal_views``: in which cameras. The config names one
combination of these (``model.nerf.proposals``, :data:`PROPOSAL_MODES`: paper or fast); the constructor
takes them one by one. ``sphere_unet_width``: the U-Net's first-stage width.

Host syncs: the per-step path reads no tensor into Python where it can be avoided (the calibration shift
and its EMA stay tensor ops); what remains are the sphere-map size, read once per forward (the camera
geometry, ``SphereGeometry``, is shared by the levels through ``SphereGeometryCache``), and the nonzero()
calls that size the evaluated point sets.
"""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybridocc.data.batch import NUM_LEVELS
from hybridocc.geometry import CameraViews, Rays, VoxelGrid, pixel_rays, project_points, transform_points
from hybridocc.model.nerf import rng
from hybridocc.model.nerf.encoding import PositionalEncoding
from hybridocc.model.nerf.fields import ResnetField, TinyField
from hybridocc.model.nerf.loss import NerfLoss
from hybridocc.model.nerf.ray_samplers import SAMPLERS, RayBatch, SamplerSpec, rendered_intervals
from hybridocc.model.nerf.render import INTERVALS, density_to_occupancy, render_depth
from hybridocc.model.nerf.sampling import closest_mean_distance
from hybridocc.model.nerf.sphere_unet import SphereUNet
from hybridocc.model.nerf.spherical import SphereGeometry, SphericalFeatures
from hybridocc.model.outputs import BranchOutput, DepthDistribution, LevelTargets, OccupancyGuide, RenderedDepth
from hybridocc.model.transformer.depth_cue import CameraDepth

FIELDS: dict[str, tuple[type[nn.Module], int, int]] = {"resnet": (ResnetField, 512, 3), "tiny": (TinyField, 64, 2)}
"""Field name (``model.nerf.field``) -> (class, default width, default blocks)."""


@dataclass
class NerfLevelOutput:
    """What one level of the NeRF branch returns for the losses. R rays, S samples per ray, Q voxel
    evaluations for BCE (one per (voxel, camera that sees it))."""

    level: int
    """Index into the branch's levels (0 = the first NeRF level, V2)."""
    depth_pred: Tensor
    """(R,) rendered camera z-depth."""
    depth_target: Tensor
    """(R,) LiDAR z-depth at the ray's pixel (near <= target <= far)."""
    ray_batch: Tensor
    """(R,) long batch element of each ray."""
    ray_camera: Tensor
    """(R,) long camera index of each ray."""
    ray_pixel: Tensor
    """(R, 2) pixel centre (u, v) of each ray in the input image."""
    t: Tensor
    """(R, S) sample camera z-depths, sorted."""
    weights: Tensor
    """(R, S) rendering weights (sum <= 1)."""
    sigma: Tensor
    """(R, S) densities at the samples."""
    bce_sigma: Tensor
    """(Q,) densities at sampled voxel centres of this level."""
    bce_target: Tensor
    """(Q,) float 1 = occupied voxel, 0 = empty."""
    bce_batch: Tensor
    """(Q,) long batch element."""
    bce_camera: Tensor
    """(Q,) long camera in whose frame and features sigma was evaluated."""
    bce_voxel: Tensor
    """(Q,) long flat voxel index in this level's grid."""
    voxel_size: float
    """s_l (metres) of this level, for occupancy = 1 - exp(-sigma * s_l)."""
    gaussian_means: Tensor | None = None
    """(R, G) probabilistic sampler's Gaussian means (z-depth), None for other samplers."""
    gaussian_stds: Tensor | None = None
    """(R, G) their standard deviations."""
    depth_inside: Tensor | None = None
    """(R,) bool: the ray's LiDAR hit lies inside the voxel grid (None: not known, e.g. no grid given)."""
    depth_mask: Tensor | None = None
    """(R,) bool: the rays the depth loss uses (``depth_outside="drop"``: the inside ones), None = every ray."""

    @property
    def num_rays(self) -> int:
        return int(self.depth_pred.shape[0])

    @property
    def bce_occupancy(self) -> Tensor:
        """(Q,) occupancy probability 1 - exp(-sigma * s_l). For a stable BCE use the density directly:
        -log p = -log(-expm1(-x)), -log(1 - p) = x with x = sigma * s_l."""
        if self.bce_sigma.numel() == 0:
            return torch.zeros_like(self.bce_sigma)
        return density_to_occupancy(self.bce_sigma, self.voxel_size)

    def gaussian_distance(self) -> Tensor | None:
        """(R,) |closest Gaussian mean - LiDAR depth| (the 'gaussian' loss term), None without Gaussians."""
        if self.gaussian_means is None:
            return None
        return closest_mean_distance(self.gaussian_means, self.depth_target)


def _voxel_size(grid: VoxelGrid) -> float:
    return float(sum(grid.voxel_size) / 3.0)


PRIOR_MOMENTUM = 0.01
"""EMA rate of the occupied fractions behind the proposal calibration (about the last 100 steps)."""


def occupancy_logit(density: Tensor, voxel_size: float) -> Tensor:
    """log-odds of occupancy 1 - exp(-sigma * s): log(expm1(sigma * s)), exact for large sigma * s too."""
    x = density * voxel_size
    return torch.where(x > 20.0, x, torch.log(torch.expm1(x.clamp(max=20.0)).clamp_min(1e-30)))


def calibrated_occupancy(density: Tensor, voxel_size: float, shift: float | Tensor | None) -> Tensor:
    """sigmoid(logit(1 - exp(-sigma * s)) + shift): the occupancy with its prior moved by ``shift`` log-odds
    (shift 0 or None = density_to_occupancy, exactly). ``shift`` may be a 0-d tensor (``prior_shift``):
    then both forms are computed and the zero test is a tensor op, so that nothing is read to the host."""
    if shift is None or (not isinstance(shift, Tensor) and shift == 0.0):
        return density_to_occupancy(density, voxel_size)
    if not isinstance(shift, Tensor):
        return torch.sigmoid(occupancy_logit(density, voxel_size) + shift)
    if shift.ndim != 0:
        raise ValueError(f"calibrated_occupancy: shift must be a float or a 0-d tensor, got {tuple(shift.shape)}")
    return torch.where(shift == 0, density_to_occupancy(density, voxel_size),
                       torch.sigmoid(occupancy_logit(density, voxel_size) + shift))


class _GradScale(torch.autograd.Function):
    """Identity forward; the backward multiplies the gradient by ``scale`` (a float)."""

    @staticmethod
    def forward(ctx, x: Tensor, scale: float) -> Tensor:
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: Tensor):
        return grad * ctx.scale, None


def scale_gradient(x: Tensor, scale: float) -> Tensor:
    """x unchanged, with its gradient multiplied by ``scale`` in the backward pass (1: x itself)."""
    return x if scale == 1.0 else _GradScale.apply(x, float(scale))


def implicit_only_stats(occupancy: Tensor, explicit: Tensor | None, labels: Tensor,
                        threshold: float | Tensor) -> dict[str, Tensor]:
    """The implicit-only proposals of a training step (occupancy >= threshold, outside O_exp): their number
    per sample ``imp_n`` and how many of them are GT-occupied per sample ``imp_tp`` (precision = imp_tp /
    imp_n), 0-d float tensors. occupancy (B, X, Y, Z) float, explicit / labels the same shape."""
    only = occupancy >= threshold
    if explicit is not None:
        only = only & ~explicit
    b = float(occupancy.shape[0])
    tp = only & (labels >= 1) & (labels <= 254)
    return {"imp_n": only.sum().float() / b, "imp_tp": tp.sum().float() / b}


class SphereGeometryCache:
    """The last ``SphereGeometry`` a branch made, reused while its cameras are the same: the same cam2img
    tensor object (held by a weak reference, so the cache keeps no batch alive), not modified in place
    since (its version counter), with the same image size, margin and device. The NeRF branch refreshes it
    at its first level of each forward, so one geometry (one host read) serves the levels of one forward.
    Not pickled (a copy starts empty)."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self._ref: weakref.ref | None = None
        self._key: tuple | None = None
        self._geometry: SphereGeometry | None = None

    @staticmethod
    def _key_of(cam2img: Tensor, image_hw: tuple[int, int], margin_deg: tuple[float, float], device) -> tuple:
        version = -1 if cam2img.is_inference() else cam2img._version  # inference tensors keep no version
        return (tuple(int(v) for v in image_hw), tuple(float(v) for v in margin_deg), torch.device(device),
                tuple(cam2img.shape), version)

    def get(self, cam2img: Tensor, image_hw: tuple[int, int], margin_deg: tuple[float, float],
            device) -> SphereGeometry:
        """The geometry of cam2img (B, N, 4, 4) on ``device``: the cached one when it was made from this
        very tensor, unmodified, with these arguments; else made now (one host read) and cached."""
        key = self._key_of(cam2img, image_hw, margin_deg, device)
        held = None if self._ref is None else self._ref()
        if held is cam2img and key == self._key and self._geometry is not None:
            return self._geometry
        geometry = SphereGeometry.from_cameras(cam2img, image_hw, margin_deg, device)
        self._ref, self._key, self._geometry = weakref.ref(cam2img), key, geometry
        return geometry

    def __getstate__(self) -> dict:
        return {}

    def __setstate__(self, state: dict) -> None:
        self.clear()

    def __deepcopy__(self, memo) -> "SphereGeometryCache":
        return SphereGeometryCache()


BCE_TARGETS = ("any", "fraction")
"""``model.nerf.bce_target``: the level's own label, or the fraction of occupied finest-level voxels in it."""
FIELD_INITS = {"kaiming": 1.0, "half": 0.5, "small": 1e-2}
"""``model.nerf.field_init`` -> factor on the Kaiming-initialised output layer's weights."""
DEPTH_PRIOR_CHANNELS = 3
"""What a ``depth_prior`` field reads of the depth cue at a point: (F_p(z), p_k(z), seen)."""

DEPTH_OUTSIDE = ("keep", "drop")
"""``model.nerf.depth_outside``: what the depth loss does with LiDAR hits outside the grid."""
PROPOSAL_BINS = 20
"""Occupancy bins of the precision-controlled implicit threshold (``proposal_precision``)."""
PROPOSAL_MOMENTUM = 0.05
"""EMA rate of the per-bin proposal counts (about the last 20 steps)."""


def occupied_fraction(fine_labels: Tensor, grid: VoxelGrid) -> tuple[Tensor, Tensor]:
    """Per voxel of ``grid``: the fraction of the finest-level voxels inside it that are occupied.

    fine_labels (B, X_f, Y_f, Z_f) int (0 empty, 1..254 occupied, 255 ignore), an integer multiple f of
    grid.shape on every axis (f = 1: the level is the finest) -> fraction (B, X, Y, Z) float32 in [0, 1]
    (occupied / labelled children; 0 where none is labelled) and known (B, X, Y, Z) bool (some child labelled)."""
    if fine_labels.ndim != 4:
        raise ValueError(f"occupied_fraction: fine_labels must be (B, X, Y, Z), got {tuple(fine_labels.shape)}")
    factor = fine_labels.shape[1] // grid.shape[0]
    if factor < 1 or tuple(c * factor for c in grid.shape) != tuple(fine_labels.shape[1:]):
        raise ValueError(f"occupied_fraction: the finest labels {tuple(fine_labels.shape[1:])} are not an integer "
                         f"multiple (the same on every axis) of the level grid {grid.shape}")
    occ = ((fine_labels >= 1) & (fine_labels <= 254)).float().unsqueeze(1)  # (B, 1, Xf, Yf, Zf)
    known = (fine_labels != 255).float().unsqueeze(1)
    if factor > 1:  # counts over each f^3 block of children (the block mean times f^3)
        occ = F.avg_pool3d(occ, factor) * factor ** 3
        known = F.avg_pool3d(known, factor) * factor ** 3
    occ, known = occ.squeeze(1), known.squeeze(1)
    return occ / known.clamp_min(1.0), known > 0.5


def inside_grid(points: Tensor, grid: VoxelGrid) -> Tensor:
    """points (..., 3) in the grid frame -> (...) bool: lo <= p < hi on every axis."""
    lo = torch.tensor(grid.lo, dtype=points.dtype, device=points.device)
    hi = torch.tensor(grid.hi, dtype=points.dtype, device=points.device)
    return ((points >= lo) & (points < hi)).all(dim=-1)


def precision_threshold(hist: Tensor, precision: float, default: float) -> Tensor:
    """The lowest bin edge k / K, k >= 1, at which the proposals scoring >= it reach ``precision``: hist (K, 2)
    float [count, GT-occupied count] per occupancy bin [k/K, (k+1)/K) -> 0-d float32 threshold. Never 0 (a voxel
    the field did not evaluate has occupancy 0 and must not pass); 1 + 1/K (nothing passes) when no edge
    reaches it; ``default`` while there are no counts (or they are not finite)."""
    k = hist.shape[0]
    above = hist.flip(0).cumsum(0).flip(0)  # (K, 2): counts of bins >= k
    prec = above[:, 1] / above[:, 0].clamp_min(1e-12)
    ok = (above[:, 0] > 0) & (prec >= precision)
    ok[0] = False
    edges = torch.arange(k, device=hist.device, dtype=torch.float32) / k
    best = torch.where(ok, edges, torch.full_like(edges, 1.0 + 1.0 / k)).min()
    known = torch.isfinite(hist).all() & (hist[:, 0].sum() > 0)
    return torch.where(known, best, torch.full_like(best, float(default)))


CANDIDATES = ("all", "coarse")
"""Where ``NerfBranch.propose`` evaluates the field (its ``candidates``; :data:`PROPOSAL_MODES`)."""


def candidate_mask(probability: Tensor, coarse_grid: VoxelGrid, grid: VoxelGrid, threshold: float,
                   dilation: int) -> Tensor:
    """The voxels of ``grid`` where ``candidates="coarse"`` evaluates the density field: (B, X, Y, Z) bool.

    probability (B, X', Y', Z') float occupancy of the coarser level on coarse_grid (``grid``'s shape must
    be an integer multiple f of it, the same f on every axis); a fine voxel is a candidate when its parent
    has probability >= ``threshold`` (θ_cand), or when it lies within ``dilation`` fine voxels (Chebyshev
    distance: a (2·dilation + 1)^3 max-pool of the mask) of such a child.

    Why: the union Q_l,s = O_exp ∪ O_imp only gains from O_imp where the field says occupied but the
    coarse level did not pass θ (0.5). A θ_cand well below θ keeps every region the coarse level
    considers possibly occupied (thin and small objects the coarse voxels only partly cover), and the
    dilation keeps the surfaces just outside the coarse support, while the confidently empty bulk of
    the scene (most of the volume) is never evaluated. The price: an object that the coarse level misses
    completely (occupancy < θ_cand everywhere around it) cannot be recovered by the NeRF branch, which
    ``candidates="all"`` (the paper) can. θ_cand = 0 makes every voxel a candidate."""
    if probability.ndim != 4 or tuple(probability.shape[1:]) != tuple(coarse_grid.shape) \
            or not probability.is_floating_point():
        raise ValueError(f"candidate_mask: probability must be (B, {', '.join(map(str, coarse_grid.shape))}) float "
                         f"on the coarse grid, got {probability.dtype} {tuple(probability.shape)}")
    factor = grid.shape[0] // coarse_grid.shape[0]
    if factor < 1 or tuple(c * factor for c in coarse_grid.shape) != tuple(grid.shape):
        raise ValueError(f"candidate_mask: grid {grid.shape} is not an integer multiple (the same on every axis) "
                         f"of the coarse grid {coarse_grid.shape}")
    if not 0.0 <= float(threshold) <= 1.0 or int(dilation) < 0:
        raise ValueError(f"candidate_mask: need 0 <= threshold <= 1 and dilation >= 0, got {threshold}, {dilation}")
    mask = grid.upsample_mask(probability >= threshold, factor)  # (B, X', Y', Z') -> (B, X, Y, Z) children
    d = int(dilation)
    if d > 0:
        # (B, X, Y, Z) -> (B, 1, X, Y, Z) float -> cube max-pool (stride 1, same size) -> (B, X, Y, Z) bool
        pooled = F.max_pool3d(mask.unsqueeze(1).float(), kernel_size=2 * d + 1, stride=1, padding=d)
        mask = pooled.squeeze(1) > 0
    return mask


PROPOSAL_VIEWS = ("all", "image_first")


def proposal_pairs(inside: Tensor, in_image: Tensor) -> Tensor:
    """The (camera, voxel) pairs ``propose(proposal_views="image_first")`` evaluates.

    inside (N, P) bool: the voxel is in the camera's extended field of view (image + sphere margin,
    within far); in_image (N, P) bool: its centre projects into the camera's image (``project_points``'
    visibility, the rule of the Transformer's queries). A pair is kept where both hold, and, for a voxel
    that no image holds, wherever it is inside (a margin: the sphere U-Net's fill is all there is).
    -> (N, P) bool, a subset of ``inside`` with at least one pair for every voxel inside some camera.
    """
    seen = inside & in_image
    return seen | (inside & ~seen.any(dim=0, keepdim=True))


@dataclass(frozen=True)
class ProposalMode:
    """Where and in which cameras ``NerfBranch.propose`` evaluates the density field: the constructor's
    ``candidates``, ``candidate_threshold``, ``candidate_dilation``, ``skip_explicit`` and ``proposal_views``
    (threshold and dilation are read with candidates="coarse" only)."""

    candidates: str
    candidate_threshold: float
    candidate_dilation: int
    skip_explicit: bool
    proposal_views: str


PROPOSAL_MODES: dict[str, ProposalMode] = {
    "paper": ProposalMode(candidates="all", candidate_threshold=0.1, candidate_dilation=0, skip_explicit=False,
                          proposal_views="all"),
    "fast": ProposalMode(candidates="coarse", candidate_threshold=0.1, candidate_dilation=0, skip_explicit=True,
                         proposal_views="image_first"),
}
"""``model.nerf.proposals`` -> what ``propose`` does. paper: the field at every voxel centre in every camera whose
extended view holds it, fused by max (the paper's evaluation). fast: only at the children of coarse voxels with
occupancy >= θ_cand = 0.1, not dilated, never at O_exp, in the image cameras first (see ``candidate_mask``,
``proposal_pairs`` and the config key's docstring for what each part costs and gives up)."""


def check_far_covers_grid(far: float, grid: VoxelGrid) -> None:
    """``model.nerf.far`` must reach the grid's farthest corner from the grid-frame origin (where the rig
    is): beyond far the field is never trained, so the branch would propose from encodings it never saw.
    Refused with the value to use rather than raised silently: far also sets the training rays' range."""
    import itertools
    import math

    corner = max(math.sqrt(sum(c * c for c in p)) for p in itertools.product(*zip(grid.lo, grid.hi)))
    if far < corner:
        raise ValueError(f"model.nerf.far={far:g} does not reach the grid's farthest corner ({corner:.1f} m from the "
                         f"grid-frame origin, grid lo {list(grid.lo)} hi {list(grid.hi)}): set model.nerf.far >= "
                         f"{math.ceil(corner)}")


class NerfBranch(nn.Module):
    """Per-level NeRF branch; one density field per level (one shared if ``shared_field``).

    feat_channels: C of the image feature maps X_l; levels: number of NeRF levels (3 for V2..V4);
    level_ids: the model levels they serve, in field order (default 1..levels: V2..V4 of V1..V4);
    field: 'resnet' (SceneRF ResnetFC, width default 512, num_blocks default 3) or 'tiny' (width
    default 64, num_blocks = hidden layers default 2); pe_freqs / pe_scale: positional encoding of
    camera-frame points divided by pe_scale (1.0: metric coordinates as SceneRF; None: far); sampler: 'occupancy_aware' (num_candidates
    uniform candidates -> points_per_ray), 'probabilistic' (points_per_ray / 2 uniform + num_gaussians
    Gaussians sharing the other half), 'hierarchical' (points_per_ray / 2 coarse + the rest fine) or
    'uniform'; rays_per_camera: LiDAR pixels per camera per step; near, far: sampling range (metres of
    z-depth, LiDAR targets outside it are dropped); margin_deg: (vertical, horizontal) sphere margin;
    proposal_chunk: points per field call in ``propose``; bce_voxels: voxels per sample for BCE;
    loss: the level loss (``NerfLoss``, default weights if None); intervals: render_depth's delta
    convention ("previous": the paper's, "next": forward differences with a 1e10 last interval);
    calibrate: shift the proposal occupancy's log-odds by logit(true occupied fraction) - logit(BCE
    sample's occupied fraction) (both EMAs over training, buffers ``occ_fraction``); sphere_unet: a
    ``SphereUNet`` per field over the sphere maps (fills the margins beyond the image); candidates:
    where ``propose`` evaluates the field, "all" (every voxel seen by a camera within far: the paper) or
    "coarse" (only ``candidate_mask(guide.probability, ..., candidate_threshold, candidate_dilation)``,
    every other voxel gets occupancy 0; without a guide, e.g. the first level of the no-Transformer
    ablation, every voxel); skip_explicit: leave the guide's explicit voxels (``OccupancyGuide.explicit``,
    O_exp) out of the evaluated set as well (occupancy 0 there). Q_l,s = O_exp ∪ O_imp is the same either
    way: an explicit voxel is a query whatever the field says. What changes is only the proposal volume
    itself at O_exp (0 instead of the field's value) and so the ranking among explicit voxels when a
    ``max_queries`` cap binds on explicit proposals alone (then by the coarse occupancy only);
    sphere_unet_width: width of the sphere U-Net's first stage (None: the U-Net's default, max(8, C));
    sphere_unet_stride: 1 (the U-Net at the maps' resolution) or 2 (at half resolution, output upsampled);
    proposal_views: which cameras ``propose`` evaluates a voxel in, "all" (every camera whose extended
    field of view, image + margin, holds it: the paper's max over cameras) or "image_first" (the cameras
    whose image holds its projection; the margin cameras only for a voxel that no image sees), see
    :func:`proposal_pairs` (the config sets these five together, :data:`PROPOSAL_MODES`); encoder_grad: False = the branch reads its image features detached (L_imp trains
    the fields and sphere U-Nets only, never the encoder); query_prior: also return ``BranchOutput.prior``, the
    field's occupancy at every voxel the level can query (``model.nerf.query_prior``); depth_prior: the field
    also reads the depth cue's distribution at each point (:data:`DEPTH_PRIOR_CHANNELS` more feature inputs, from
    the ``depth`` given to ``forward`` / ``build_sphere``; ``model.nerf.depth_prior``).

    Built from the config by :meth:`from_config` (``model.nerf`` and the loss weights of ``loss``).
    """

    needs_depth = True
    """It trains on LiDAR depth (``LevelTargets.depth``): the rays' targets."""

    @classmethod
    def from_config(cls, cfg, feat_channels: int, grid: VoxelGrid) -> "NerfBranch":
        """The branch of ``model.nerf`` (its ``proposals`` mode from :data:`PROPOSAL_MODES`; + ``loss.silog_lambda``
        / ``depth_weight`` / ``bce_weight``, ``model.transformer``'s threshold and ``runtime.proposal_chunk``) for
        FPN maps of ``feat_channels`` channels over the finest grid
        ``grid``. Refuses a far that does not reach the grid's corners (:func:`check_far_covers_grid`) and
        levels that are not distinct, increasing model levels V2..V4 (all of them without the Transformer)."""
        n, t, l = cfg.model.nerf, cfg.model.transformer, cfg.loss
        if n.proposals not in PROPOSAL_MODES:
            raise ValueError(f"model.nerf.proposals={n.proposals!r}: expected one of {', '.join(PROPOSAL_MODES)}")
        check_far_covers_grid(n.far, grid)
        levels = tuple(int(v) for v in n.levels)
        if not levels or list(levels) != sorted(set(levels)):
            raise ValueError(f"model.nerf.levels={list(levels)}: expected distinct model levels from 2 (V2) to "
                             f"{NUM_LEVELS} (V{NUM_LEVELS}) in increasing order")
        if not t.enabled and levels != tuple(range(2, NUM_LEVELS + 1)):
            raise ValueError(f"model.nerf.levels={list(levels)}: the no-Transformer ablation needs the NeRF branch "
                             f"at every level from V2 to V{NUM_LEVELS}")
        return cls(
            feat_channels=feat_channels, levels=len(levels), level_ids=tuple(v - 1 for v in levels), field=n.field,
            width=n.width, num_blocks=n.num_blocks,
            pe_freqs=n.pe_freqs, pe_scale=1.0 if n.pe_space == "metric" else n.far, sampler=n.sampler,
            points_per_ray=n.points_per_ray,
            num_candidates=n.num_candidates, rays_per_camera=n.rays_per_camera, near=n.near, far=n.far,
            margin_deg=n.margin_deg, proposal_chunk=cfg.runtime.proposal_chunk, bce_voxels=n.bce_voxels,
            shared_field=n.shared_field, loss=NerfLoss(l.silog_lambda, l.depth_weight, l.bce_weight,
                                                   free_space_weight=l.free_space_weight,
                                                   surface_weight=l.surface_weight, ray_margin=l.ray_margin),
            intervals=n.intervals, calibrate=n.calibrate, sphere_unet=n.sphere_unet,
            **dataclasses.asdict(PROPOSAL_MODES[n.proposals]),
            sphere_unet_width=n.sphere_unet_width or None, sphere_unet_stride=n.sphere_unet_stride,
            bce_target=n.bce_target, field_init=n.field_init, depth_outside=n.depth_outside,
            proposal_precision=n.proposal_precision, proposal_threshold=n.proposal_threshold, threshold=t.threshold,
            grad_warmup=n.grad_warmup, encoder_grad=n.encoder_grad, query_prior=n.query_prior,
            # like the cue it reads, not read without the Transformer (build_model refuses it without the cue)
            depth_prior=bool(n.depth_prior and t.enabled and t.depth_cue),
        )

    def __init__(
        self,
        feat_channels: int,
        levels: int = 3,
        field: str = "resnet",
        width: int | None = None,
        num_blocks: int | None = None,
        pe_freqs: int = 6,
        pe_scale: float | None = None,
        sampler: str = "occupancy_aware",
        points_per_ray: int = 32,
        num_candidates: int = 128,
        rays_per_camera: int = 1024,
        near: float = 0.5,
        far: float = 60.0,
        margin_deg: tuple[float, float] = (8.0, 20.0),
        proposal_chunk: int = 65536,
        bce_voxels: int = 4096,
        shared_field: bool = False,
        num_gaussians: int = 4,
        gaussian_base_std: float = 2.0,
        gaussian_eps: float = 1.5,
        level_ids: tuple[int, ...] | None = None,
        loss: NerfLoss | None = None,
        intervals: str = "previous",
        calibrate: bool = True,
        sphere_unet: bool = False,
        candidates: str = "all",
        candidate_threshold: float = 0.1,
        candidate_dilation: int = 0,
        skip_explicit: bool = False,
        sphere_unet_width: int | None = None,
        proposal_views: str = "all",
        sphere_unet_stride: int = 1,
        bce_target: str = "any",
        field_init: str = "kaiming",
        depth_outside: str = "keep",
        proposal_precision: float = 0.0,
        proposal_threshold: float = 0.0,
        threshold: float = 0.5,
        grad_warmup: int = 0,
        encoder_grad: bool = True,
        query_prior: bool = False,
        depth_prior: bool = False,
    ) -> None:
        super().__init__()
        if field not in FIELDS:
            raise ValueError(f"NerfBranch: field must be one of {tuple(FIELDS)}, got {field!r}")
        if sampler not in SAMPLERS:
            raise ValueError(f"NerfBranch: sampler must be one of {tuple(SAMPLERS)}, got {sampler!r}")
        if feat_channels < 1 or levels < 1 or points_per_ray < 2 or rays_per_camera < 1:
            raise ValueError(
                f"NerfBranch: need feat_channels, levels, rays_per_camera >= 1 and points_per_ray >= 2, got "
                f"{feat_channels}, {levels}, {rays_per_camera}, {points_per_ray}"
            )
        if not far > near >= 0:
            raise ValueError(f"NerfBranch: need 0 <= near < far, got near={near}, far={far}")
        if intervals not in INTERVALS:
            raise ValueError(f"NerfBranch: intervals must be one of {INTERVALS}, got {intervals!r}")
        if proposal_chunk < 1 or bce_voxels < 0:
            raise ValueError(f"NerfBranch: need proposal_chunk >= 1 and bce_voxels >= 0, got {proposal_chunk}, {bce_voxels}")
        if candidates not in CANDIDATES:
            raise ValueError(f"NerfBranch: candidates must be one of {CANDIDATES}, got {candidates!r}")
        if not 0.0 <= float(candidate_threshold) <= 1.0 or int(candidate_dilation) < 0:
            raise ValueError(f"NerfBranch: need 0 <= candidate_threshold <= 1 and candidate_dilation >= 0, got "
                             f"{candidate_threshold}, {candidate_dilation}")
        if sphere_unet_width is not None and int(sphere_unet_width) < 1:
            raise ValueError(f"NerfBranch: sphere_unet_width must be >= 1 or None, got {sphere_unet_width}")
        if proposal_views not in PROPOSAL_VIEWS:
            raise ValueError(f"NerfBranch: proposal_views must be one of {PROPOSAL_VIEWS}, got {proposal_views!r}")
        if bce_target not in BCE_TARGETS:
            raise ValueError(f"NerfBranch: bce_target must be one of {BCE_TARGETS}, got {bce_target!r}")
        if field_init not in FIELD_INITS:
            raise ValueError(f"NerfBranch: field_init must be one of {tuple(FIELD_INITS)}, got {field_init!r}")
        if depth_outside not in DEPTH_OUTSIDE:
            raise ValueError(f"NerfBranch: depth_outside must be one of {DEPTH_OUTSIDE}, got {depth_outside!r}")
        if not 0.0 <= float(proposal_precision) < 1.0:
            raise ValueError(f"NerfBranch: proposal_precision must be in [0, 1), got {proposal_precision}")
        if not 0.0 <= float(proposal_threshold) <= 1.0:
            raise ValueError(f"NerfBranch: proposal_threshold must be in [0, 1] (0 = θ), got {proposal_threshold}")
        if float(proposal_threshold) > 0 and float(proposal_precision) > 0:
            raise ValueError(f"NerfBranch: proposal_threshold={proposal_threshold} and proposal_precision="
                             f"{proposal_precision} both set the implicit threshold; set one of them (the other 0)")
        if int(grad_warmup) < 0:
            raise ValueError(f"NerfBranch: grad_warmup must be >= 0 training steps, got {grad_warmup}")
        self.bce_target, self.field_init, self.depth_outside = bce_target, field_init, depth_outside
        self.grad_warmup = int(grad_warmup)
        self.encoder_grad = bool(encoder_grad)
        self.query_prior = bool(query_prior)
        self.depth_prior = bool(depth_prior)
        self.proposal_precision, self.threshold = float(proposal_precision), float(threshold)
        self.fixed_threshold = float(proposal_threshold)
        self.candidates, self.skip_explicit = candidates, bool(skip_explicit)
        self.proposal_views = proposal_views
        self.candidate_threshold, self.candidate_dilation = float(candidate_threshold), int(candidate_dilation)
        self.feat_channels, self.num_levels = int(feat_channels), int(levels)
        self.field_kind, self.sampler_kind = field, sampler
        self.points_per_ray, self.rays_per_camera = int(points_per_ray), int(rays_per_camera)
        self.near, self.far = float(near), float(far)
        self.margin_deg = (float(margin_deg[0]), float(margin_deg[1]))
        self.proposal_chunk, self.bce_voxels = int(proposal_chunk), int(bce_voxels)
        self.shared_field = bool(shared_field)
        self.level_ids = tuple(range(1, self.num_levels + 1)) if level_ids is None else tuple(int(i) for i in level_ids)
        if len(self.level_ids) != self.num_levels or len(set(self.level_ids)) != self.num_levels:
            raise ValueError(f"NerfBranch: level_ids must be {self.num_levels} distinct model levels, got {level_ids}")
        self.loss = NerfLoss() if loss is None else loss
        self.intervals, self.calibrate = intervals, bool(calibrate)
        # (levels, 2): EMA of [true occupied fraction of the level, occupied fraction of the BCE sample];
        # NaN until the first training step (then no shift). Persistent: evaluation reads them back. Only
        # with ``calibrate``, so that a checkpoint from before the switch loads with calibrate=false.
        self.register_buffer("occ_fraction", torch.full((self.num_levels, 2), float("nan")) if self.calibrate else None)
        # (levels, PROPOSAL_BINS, 2): EMA of [implicit-only proposals, of them GT-occupied] per occupancy bin,
        # behind the precision-controlled threshold; only with proposal_precision > 0 (older checkpoints load).
        self.register_buffer("proposal_counts", torch.zeros(self.num_levels, PROPOSAL_BINS, 2)
                             if self.proposal_precision > 0 else None)
        # training forwards seen, behind the encoder-gradient warm-up; only with grad_warmup > 0
        self.register_buffer("steps_seen", torch.zeros((), dtype=torch.int64) if self.grad_warmup > 0 else None)

        self.pe = PositionalEncoding(pe_freqs, include_input=True, scale=float(pe_scale) if pe_scale else self.far)
        # +1: the sphere validity channel; + DEPTH_PRIOR_CHANNELS: the depth cue's evidence at the point
        feat_dim = self.feat_channels + 1 + (DEPTH_PRIOR_CHANNELS if self.depth_prior else 0)
        in_dim = self.pe.out_dim
        num_fields = 1 if shared_field else self.num_levels
        cls, default_width, default_blocks = FIELDS[field]
        self.fields = nn.ModuleList(cls(feat_dim, in_dim, width or default_width, num_blocks or default_blocks)
                                    for _ in range(num_fields))
        if FIELD_INITS[field_init] != 1.0:
            for f in self.fields:
                f.scale_output_(FIELD_INITS[field_init])
        self.sphere_nets = (nn.ModuleList(SphereUNet(self.feat_channels, sphere_unet_width, sphere_unet_stride)
                                          for _ in range(num_fields))
                            if sphere_unet else None)

        spec = SamplerSpec(self.points_per_ray, int(num_candidates), int(num_gaussians), float(gaussian_base_std),
                           float(gaussian_eps), feat_dim, in_dim, num_fields)
        self.sampler = SAMPLERS[sampler](spec)
        self.geometry_cache = SphereGeometryCache()  # the cameras' sphere geometry, shared by the levels
        self.measure_everywhere = False
        """Evaluation only: also give O_imp of the field evaluated at every voxel (``BranchOutput.measured``)."""

    @property
    def depth_range(self) -> tuple[float, float]:
        """(near, far) camera z-depth in metres of the rays it renders (LiDAR targets outside are not drawn)."""
        return self.near, self.far

    # ------------------------------------------------------------------------------ helpers
    def build_sphere(self, feats: Tensor, views: CameraViews, level_idx: int = 0,
                     depth: DepthDistribution | None = None) -> SphericalFeatures:
        """Sphere maps of feats (B, N, C, h, w) with this branch's margin (through the level's sphere U-Net
        when ``sphere_unet``), to pass to ``forward_level`` and ``propose`` of the same level (built once
        instead of twice). The camera geometry comes from ``geometry_cache`` (made once for the levels of
        one forward); the maps are those of a separate ``SphericalFeatures.build``, bit for bit. ``depth``:
        the depth cue's distribution of the same cameras, which a ``depth_prior`` field reads (needed then,
        ignored otherwise)."""
        camera_depth = None
        if self.depth_prior:
            if depth is None:
                raise ValueError("NerfBranch: depth_prior=True: the field reads the depth cue's distribution, "
                                 "pass it (build_sphere(..., depth=...), forward(..., depth=...)); the model needs "
                                 "model.transformer.depth_cue=true")
            camera_depth = CameraDepth.of(depth.logits, depth.far, views)
        geometry = self.geometry_cache.get(views.cam2img, views.image_hw, self.margin_deg, feats.device)
        sphere = SphericalFeatures.build(feats, views.cam2img, views.image_hw, self.margin_deg, geometry=geometry)
        sphere.depth = camera_depth
        if self.sphere_nets is None:
            return sphere
        b, n, cc, hs, ws = sphere.maps.shape
        net = self.sphere_nets[self._field_index(level_idx)]
        flat = sphere.maps.reshape(b * n, cc, hs, ws)  # (B, N, C', Hs, Ws) -> (B·N, C', Hs, Ws), a view
        # without autograd the U-Net adds into the fresh maps (one map volume less at the memory peak)
        inplace = not torch.is_grad_enabled() and flat.is_contiguous(memory_format=torch.channels_last)
        maps = net(flat, inplace=inplace).reshape(b, n, cc, hs, ws)  # -> U-Net -> (B, N, C', Hs, Ws)
        return SphericalFeatures(maps=maps, h_range=sphere.h_range, v_range=sphere.v_range, depth=camera_depth)

    def prior_shift(self, level_idx: int) -> Tensor:
        """Log-odds added to this level's proposal occupancy, a 0-d float64 tensor on the buffers' device:
        logit(true fraction) - logit(sampled fraction) (both clamped to [1e-4, 1 - 1e-4]) when
        ``calibrate`` and the fractions are known, else 0. A tensor op: nothing is read to the host."""
        idx = self._check_level(level_idx)
        if not self.calibrate or self.occ_fraction is None:
            return torch.zeros((), dtype=torch.float64, device=next(self.fields[0].parameters()).device)
        f = self.occ_fraction[idx].double()  # (2,) [true, sampled]
        eps = 1e-4
        c = f.clamp(eps, 1 - eps)
        logit = torch.log(c / (1 - c))  # (2,)
        return torch.where(torch.isfinite(f).all(), logit[0] - logit[1], torch.zeros_like(logit[0]))

    def _check_level(self, level_idx: int) -> int:
        if not 0 <= level_idx < self.num_levels:
            raise ValueError(f"NerfBranch: level_idx must be in [0, {self.num_levels}), got {level_idx}")
        return level_idx

    @torch.no_grad()
    def _track_fractions(self, level_idx: int, labels: Tensor, bce_target: Tensor,
                         fraction: tuple[Tensor, Tensor] | None = None) -> None:
        """EMA update of the level's [true, sampled] occupied fractions (training, with BCE samples). The
        true fraction is that of the level's labels, or with ``fraction`` (``occupied_fraction``'s
        (fraction, known) volumes, bce_target="fraction") the mean occupied fraction of the labelled voxels.
        The counts are summed over torch.distributed ranks first, so every rank (and a 1-process run of the
        same global batch) tracks the same fractions."""
        import torch.distributed as dist

        if fraction is None:
            occ = ((labels >= 1) & (labels <= 254)).sum()
            counts = torch.stack([occ, occ + (labels == 0).sum()]).double()
        else:
            frac, known = fraction
            counts = torch.stack([(frac * known).double().sum(), known.double().sum()])
        counts = torch.cat([counts, torch.stack([bce_target.double().sum(), torch.tensor(float(bce_target.numel()),
                                                 dtype=torch.float64, device=bce_target.device)]).to(counts.device)])
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            dist.all_reduce(counts)
        occ_n, known, bce_sum, bce_n = counts.unbind()  # float64 scalars, on the device (no host read)
        new = torch.stack([occ_n / known, bce_sum / bce_n]).to(self.occ_fraction)  # one float64 -> float32 rounding
        old = self.occ_fraction[level_idx]
        updated = torch.where(torch.isfinite(old), old + PRIOR_MOMENTUM * (new - old), new)
        # nothing known (no labelled voxel or no BCE sample): keep the tracked fractions
        self.occ_fraction[level_idx] = torch.where((known > 0) & (bce_n > 0), updated, old)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        # Checkpoints from before the calibration buffers load as "no shift known yet" (NaN).
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)
        for key in (prefix + "occ_fraction", prefix + "proposal_counts", prefix + "steps_seen"):
            if key in missing_keys:
                missing_keys.remove(key)

    def _sphere(self, sphere, feats, views, level_idx: int = 0) -> SphericalFeatures:
        if sphere is None:
            return self.build_sphere(feats, views, level_idx)
        b, n = feats.shape[:2]
        if tuple(sphere.maps.shape[:3]) != (b, n, self.feat_channels + 1):
            raise ValueError(f"NerfBranch: sphere maps {tuple(sphere.maps.shape)} do not match feats {tuple(feats.shape)}")
        return sphere

    def field_for(self, level_idx: int) -> nn.Module:
        """The density field of this branch's level ``level_idx`` (0 = its first level)."""
        return self.fields[self._field_index(level_idx)]

    def _field_index(self, level_idx: int) -> int:
        if not 0 <= level_idx < self.num_levels:
            raise ValueError(f"NerfBranch: level_idx must be in [0, {self.num_levels}), got {level_idx}")
        return 0 if self.shared_field else level_idx

    def _lookup(self, sphere: SphericalFeatures, camera: Tensor, points: Tensor) -> Tensor:
        """The field's feature input at camera-frame points (P, 3), each in camera ``camera`` (P,) flat b * N + n
        -> (P, F): the sphere maps' features and validity, with ``depth_prior`` then the depth cue's
        (F_p(z), p_k(z), seen) at the point (``point_depth_evidence``)."""
        feat, _ = sphere.lookup_flat(camera, points)  # (P, C + 1)
        if not self.depth_prior:
            return feat
        if sphere.depth is None:
            raise ValueError("NerfBranch: depth_prior=True, but the sphere maps carry no depth cue distribution "
                             "(build them with build_sphere(..., depth=...))")
        return torch.cat([feat, sphere.depth.at(camera, points).to(feat.dtype)], dim=1)  # (P, C + 1 + 3)

    def _evaluate(self, field: nn.Module, sphere: SphericalFeatures, camera: Tensor, points: Tensor) -> Tensor:
        """Field at camera-frame points (..., 3), each in camera ``camera`` (...) flat b * N + n -> sigma (...)."""
        feat = self._lookup(sphere, camera.reshape(-1), points.reshape(-1, 3))  # (...) -> (P,), (..., 3) -> (P, 3)
        sigma = field(feat.to(points.dtype), self.pe(points.reshape(-1, 3)))  # (P, F), (P, E) -> (P,)
        return sigma.reshape(points.shape[:-1])  # (P,) -> (...)

    def _select_rays(self, depth: Tensor, generator: torch.Generator | None, budget: int) -> tuple[Tensor, Tensor, Tensor]:
        """depth (B, N, H, W) -> pixels (B, N, k, 2) centres, target (B, N, k), selected (B, N, k) bool.

        Up to ``budget`` pixels per camera, uniformly without replacement among the pixels with
        near <= depth <= far (random keys, invalid pixels keyed -1, top-k)."""
        b, n, h, w = depth.shape
        flat = depth.reshape(b, n, h * w)  # (B, N, H, W) -> (B, N, H·W)
        valid = (flat > 0) & (flat >= self.near) & (flat <= self.far) & torch.isfinite(flat)
        k = min(int(budget), h * w)
        keys = torch.where(valid, rng.uniform(tuple(flat.shape), generator, depth.device), torch.full_like(flat, -1.0))
        top = keys.topk(k, dim=-1)
        idx = top.indices
        pixels = torch.stack([(idx % w).to(depth.dtype) + 0.5, (idx // w).to(depth.dtype) + 0.5], dim=-1)
        return pixels, flat.gather(-1, idx), top.values >= 0

    def _select_voxels(self, labels: Tensor, generator: torch.Generator | None) -> tuple[Tensor, Tensor, Tensor]:
        """labels (B, X, Y, Z) int -> (batch (Q0,), flat voxel (Q0,), target (Q0,) float).

        Per batch element up to bce_voxels // 2 occupied voxels (labels 1..254), drawn uniformly without
        replacement, and empty voxels (label 0) filling the rest of bce_voxels; 255 (ignore) is never
        drawn. Vectorised with random keys + top-k per class."""
        b = labels.shape[0]
        flat = labels.reshape(b, -1)  # (B, X, Y, Z) -> (B, V)
        v = flat.shape[1]
        occ = (flat >= 1) & (flat <= 254)
        emp = flat == 0
        k_occ, k_all = min(self.bce_voxels // 2, v), min(self.bce_voxels, v)
        keys_o = torch.where(occ, rng.uniform((b, v), generator, labels.device), torch.full((b, v), -1.0, device=labels.device))
        keys_e = torch.where(emp, rng.uniform((b, v), generator, labels.device), torch.full((b, v), -1.0, device=labels.device))
        top_o = keys_o.topk(k_occ, dim=1)
        top_e = keys_e.topk(k_all, dim=1)
        sel_o = top_o.values >= 0
        quota = self.bce_voxels - sel_o.sum(dim=1, keepdim=True)
        sel_e = (top_e.values >= 0) & (torch.arange(k_all, device=labels.device) < quota)
        batch = torch.arange(b, device=labels.device).unsqueeze(1)
        vb = torch.cat([batch.expand(b, k_occ)[sel_o], batch.expand(b, k_all)[sel_e]])
        vi_o, vi_e = top_o.indices[sel_o], top_e.indices[sel_e]
        vi = torch.cat([vi_o, vi_e])
        # float32 1 / 0 per drawn voxel, sized by the index tensors (no host read of the counts)
        target = torch.cat([torch.ones_like(vi_o, dtype=torch.float32), torch.zeros_like(vi_e, dtype=torch.float32)])
        return vb, vi, target

    def _validate(self, feats: Tensor, views: CameraViews) -> tuple[int, int]:
        if feats.ndim != 5 or feats.shape[2] != self.feat_channels:
            raise ValueError(f"NerfBranch: feats must be (B, N, {self.feat_channels}, h, w), got {tuple(feats.shape)}")
        b, n = feats.shape[:2]
        if tuple(views.grid2cam.shape[:2]) != (b, n):
            raise ValueError(f"NerfBranch: views must hold ({b}, {n}) cameras like feats, got {tuple(views.grid2cam.shape)}")
        return b, n

    # ------------------------------------------------------------------------------ training
    def forward_level(
        self,
        level_idx: int,
        feats: Tensor,
        views: CameraViews,
        depth: Tensor,
        guide: Tensor | None = None,
        guide_grid: VoxelGrid | None = None,
        grid: VoxelGrid | None = None,
        bce_labels: Tensor | None = None,
        generator: torch.Generator | None = None,
        sphere: SphericalFeatures | None = None,
        rays_per_camera: int | None = None,
        fine_labels: Tensor | None = None,
    ) -> NerfLevelOutput:
        """Render depth along LiDAR rays and evaluate BCE voxels at one level.

        level_idx: index into this branch's fields (0 = its first level); feats (B, N, C, h, w) X_l on the
        padded input; views: the batch's cameras (cam2img, grid2cam (B, N, 4, 4), image_hw (H, W));
        depth (B, N, H, W) sparse LiDAR z-depth (0 = none); guide (B, X', Y', Z') bool occupancy of the
        coarser level on guide_grid (occupancy-aware sampler; None = no guide, a random subset of the
        candidates); grid: this level's VoxelGrid (needed with bce_labels); bce_labels (B, X, Y, Z) int64
        this level's labels (0 empty, 1..254 occupied, 255 ignore) or None (no BCE samples); sphere: the
        result of ``build_sphere`` on the same inputs, to share it with ``propose`` (built here if None);
        rays_per_camera: this call's ray budget (default: the branch's); fine_labels (B, X_f, Y_f, Z_f) the
        finest level's labels (needed with bce_target="fraction").
        The rays' LiDAR hits are tested against ``grid`` (``depth_inside``); with depth_outside="drop" the
        depth loss leaves out the rays whose hit lies outside it (``depth_mask``).
        """
        b, n = self._validate(feats, views)
        cam2img, grid2cam, image_hw = views.cam2img, views.grid2cam, views.image_hw
        if depth.shape != (b, n, int(image_hw[0]), int(image_hw[1])):
            raise ValueError(f"NerfBranch: depth must be ({b}, {n}, {image_hw[0]}, {image_hw[1]}), got {tuple(depth.shape)}")
        field = self.field_for(level_idx)
        dtype = feats.dtype if feats.dtype in (torch.float32, torch.float64) else torch.float32
        sphere = self._sphere(sphere, feats, views, level_idx)
        jitter = self.training

        pixels, target, selected = self._select_rays(depth.to(dtype), generator, rays_per_camera or self.rays_per_camera)
        rays_cam = pixel_rays(pixels, cam2img.to(dtype))
        rays_grid = pixel_rays(pixels, (cam2img.to(torch.float64) @ grid2cam.to(torch.float64)).to(dtype))
        ar_b, ar_n = torch.arange(b, device=feats.device), torch.arange(n, device=feats.device)
        bn = torch.stack(torch.meshgrid(ar_b, ar_n, indexing="ij"), -1)
        bn = bn.unsqueeze(2).expand(b, n, selected.shape[2], 2)[selected]  # (R, 2)
        ray_batch, ray_camera = bn[:, 0], bn[:, 1]
        camera = ray_batch * n + ray_camera
        origins, dirs = rays_cam.origins[selected], rays_cam.directions[selected]  # (R, 3); origins are 0
        target, pixels = target[selected], pixels[selected]
        cam_rays = Rays(origins, dirs)
        grid_rays = Rays(rays_grid.origins[selected], rays_grid.directions[selected])  # (R, 3)
        depth_inside = depth_mask = None
        if grid is not None:
            depth_inside = inside_grid(grid_rays.at(target.unsqueeze(-1))[:, 0], grid)  # (R, 1, 3) -> (R,)
            if self.depth_outside == "drop":
                depth_mask = depth_inside

        def density(t: Tensor) -> Tensor:  # t (R, S) -> sigma (R, S)
            return self._evaluate(field, sphere, camera.unsqueeze(1).expand(-1, t.shape[1]), cam_rays.at(t))

        def inputs(t: Tensor) -> tuple[Tensor, Tensor]:  # t (R, S) -> (feat (R·S, F), PE (R·S, P))
            pts = cam_rays.at(t).reshape(-1, 3)  # (R, S, 3) -> (R·S, 3)
            feat = self._lookup(sphere, camera.repeat_interleave(t.shape[1]), pts)
            return feat.to(dtype), self.pe(pts)

        rays = RayBatch(cam_rays, grid_rays, ray_batch, self.near, self.far, jitter, generator, guide, guide_grid,
                        self._field_index(level_idx), density, inputs, self.intervals)
        samples = self.sampler(rays)
        t, sigma = samples.t, samples.sigma

        scale = dirs.norm(dim=-1, keepdim=True)  # metres per unit of z-depth along each ray
        dist = t * scale  # metres along the ray
        delta = None if samples.delta is None else samples.delta * scale
        depth_pred, weights = render_depth(sigma, dist, z=t, intervals=rendered_intervals(self.intervals, delta), delta=delta)

        fraction = None
        if self.bce_target == "fraction" and bce_labels is not None and self.bce_voxels > 0:
            if fine_labels is None or grid is None:
                raise ValueError("NerfBranch: bce_target='fraction' needs the finest level's labels (fine_labels) "
                                 "and this level's grid")
            fraction = occupied_fraction(fine_labels, grid)
        bce = self._bce_samples(field, sphere, grid2cam.to(dtype), grid, bce_labels, generator, b, n, dtype,
                                None if fraction is None else fraction[0])
        if self.training and self.calibrate and self.occ_fraction is not None and bce_labels is not None:
            self._track_fractions(level_idx, bce_labels, bce[1], fraction)
        return NerfLevelOutput(
            level=level_idx, depth_pred=depth_pred, depth_target=target, ray_batch=ray_batch, ray_camera=ray_camera,
            ray_pixel=pixels, t=t, weights=weights, sigma=sigma, bce_sigma=bce[0], bce_target=bce[1],
            bce_batch=bce[2], bce_camera=bce[3], bce_voxel=bce[4],
            voxel_size=_voxel_size(grid) if grid is not None else 0.0, gaussian_means=samples.gaussian_means,
            gaussian_stds=samples.gaussian_stds, depth_inside=depth_inside, depth_mask=depth_mask,
        )

    def _bce_samples(self, field, sphere, grid2cam, grid, labels, generator, b, n, dtype, fraction=None):
        """BCE voxels (half occupied, half empty by the level's labels) evaluated in every camera that sees
        them -> (sigma, target, batch, camera, flat voxel), each (Q,). target: 1 / 0, or with ``fraction``
        ((B, X, Y, Z) float, ``occupied_fraction``) the occupied fraction of the voxel's finest children."""
        device = grid2cam.device
        empty_f = torch.zeros(0, dtype=dtype, device=device)
        empty_l = torch.zeros(0, dtype=torch.long, device=device)
        if labels is None or self.bce_voxels == 0:
            return empty_f, empty_f, empty_l, empty_l, empty_l
        if grid is None:
            raise ValueError("NerfBranch: bce_labels need this level's grid")
        if labels.shape != (b, *grid.shape) or labels.dtype in (torch.bool,) or labels.is_floating_point():
            raise ValueError(
                f"NerfBranch: bce_labels must be ({b}, {grid.shape}) integer, got {labels.dtype} {tuple(labels.shape)}"
            )
        vb, vi, target = self._select_voxels(labels, generator)
        centres = grid.index_to_point(grid.unflatten(vi), dtype)  # (Q0, 3)
        p_cam = transform_points(centres.unsqueeze(1), grid2cam[vb])  # (Q0, 1, 3) x (Q0, N, 4, 4) -> (Q0, N, 3)
        cams = torch.arange(n, device=device)
        camera = (vb.unsqueeze(1) * n + cams).reshape(-1)  # (Q0, N) -> (Q0·N,) flat b·N + n
        _, inside = sphere.to_unit_flat(camera, p_cam.reshape(-1, 3))  # (Q0, N, 3) -> (Q0·N, 3)
        inside = inside.reshape(-1, n)  # (Q0·N,) -> (Q0, N)
        q, c = inside.nonzero(as_tuple=True)
        sigma = self._evaluate(field, sphere, vb[q] * n + c, p_cam[q, c])
        if fraction is not None:
            target = fraction.reshape(b, -1)[vb, vi]  # (B, V) -> (Q0,)
        return sigma, target[q].to(dtype), vb[q], c, vi[q]

    # ------------------------------------------------------------------------------ proposal
    @torch.no_grad()
    def propose(
        self,
        level_idx: int,
        feats: Tensor,
        views: CameraViews,
        grid: VoxelGrid,
        sphere: SphericalFeatures | None = None,
        guide: OccupancyGuide | None = None,
        everywhere: bool = False,
        voxels: Tensor | None = None,
    ) -> Tensor:
        """Occupancy of the voxels of ``grid``: (B, X, Y, Z) float in [0, 1].

        Per camera occ = 1 - exp(-sigma * s_l) at the voxel centre (camera frame via grid2cam), fused
        over cameras by max; voxels outside every camera's extended field of view (or beyond far) are 0.
        The caller thresholds (theta = 0.5). Always without gradients: the proposal is thresholded, so no
        gradient could pass it, and the BCE supervision goes through ``forward_level``. Evaluated in
        chunks of ``proposal_chunk`` voxel centres and at most ``proposal_chunk`` field points per call.

        Which voxels: ``candidates="all"`` every voxel (the paper; ``guide`` is not read);
        ``candidates="coarse"`` only ``candidate_mask(guide.probability, guide.grid, grid, θ_cand,
        dilation)``, 0 elsewhere; with ``guide=None`` every voxel there too. ``skip_explicit``: minus
        ``guide.explicit`` (0 there). At an evaluated voxel the value is the one "all" gives.
        ``proposal_views="image_first"``: the max over the cameras of :func:`proposal_pairs` only.
        ``everywhere``: the paper's evaluation whatever the switches (every voxel, every camera that sees
        it): the field's occupancy alone, for measuring it (``measure_everywhere``). ``voxels`` (B, X, Y, Z) bool:
        exactly these voxels instead of the switches' candidates (in the cameras ``proposal_views`` gives).
        """
        b, n = self._validate(feats, views)
        if voxels is not None:
            if everywhere or tuple(voxels.shape) != (b, *grid.shape):
                raise ValueError(f"NerfBranch.propose: voxels must be ({b}, {', '.join(map(str, grid.shape))}) bool "
                                 f"and not with everywhere=True, got {tuple(voxels.shape)}, everywhere={everywhere}")
            candidates = voxels.bool()
        else:
            candidates = None if everywhere else self._candidate_voxels(guide, grid, b)  # (B, X, Y, Z), None = all
        field = self.field_for(level_idx)
        dtype = feats.dtype if feats.dtype in (torch.float32, torch.float64) else torch.float32
        sphere = self._sphere(sphere, feats, views, level_idx)
        g2c = views.grid2cam.to(dtype)
        s = _voxel_size(grid)
        shift = self.prior_shift(level_idx) if self.calibrate and self.occ_fraction is not None else None
        num = grid.num_voxels
        out = torch.zeros(b * num, dtype=dtype, device=feats.device)
        chunk = self.proposal_chunk
        if candidates is None and self.proposal_views != "all" and not everywhere:
            candidates = torch.ones(b, *grid.shape, dtype=torch.bool, device=feats.device)
        if candidates is not None:
            self._propose_at(candidates, field, sphere, g2c, grid, s, shift, out, views)
            return out.reshape(b, *grid.shape)  # (B·V,) -> (B, X, Y, Z)
        for start in range(0, num, chunk):
            flat = torch.arange(start, min(start + chunk, num), device=feats.device)
            centres = grid.index_to_point(grid.unflatten(flat), dtype)  # (P, 3)
            p_cam = transform_points(centres.view(1, 1, -1, 3), g2c.unsqueeze(2))  # (1, 1, P, 3) x (B, N, 1, 4, 4) -> (B, N, P, 3)
            _, inside = sphere.to_unit(p_cam)
            inside &= p_cam[..., 2] <= self.far  # never trained beyond far: no proposal from there
            bi, ni, pi = inside.nonzero(as_tuple=True)
            for s0 in range(0, int(bi.shape[0]), chunk):
                sl = slice(s0, s0 + chunk)
                sigma = self._evaluate(field, sphere, bi[sl] * n + ni[sl], p_cam[bi[sl], ni[sl], pi[sl]])
                occ = calibrated_occupancy(sigma, s, shift).to(dtype)
                out.scatter_reduce_(0, bi[sl] * num + flat[pi[sl]], occ, reduce="amax", include_self=True)
        return out.reshape(b, *grid.shape)  # (B·V,) -> (B, X, Y, Z)

    def _proposes_everywhere(self, guide: OccupancyGuide | None) -> bool:
        """Whether ``propose`` with these switches and this guide is the paper's evaluation (every voxel, every
        camera that sees it), the same as ``propose(..., everywhere=True)``."""
        every_voxel = guide is None or (self.candidates == "all" and not (self.skip_explicit and guide.explicit is not None))
        return every_voxel and self.proposal_views == "all"

    def _candidate_voxels(self, guide: OccupancyGuide | None, grid: VoxelGrid, b: int) -> Tensor | None:
        """The (B, X, Y, Z) bool voxels ``propose`` evaluates, None = every voxel ("all" without
        skip_explicit, or no guide)."""
        if guide is None:
            return None
        mask = None if self.candidates == "all" else self._coarse_candidates(guide, grid, b)
        if self.skip_explicit and guide.explicit is not None:
            if tuple(guide.explicit.shape) != (b, *grid.shape):
                raise ValueError(f"NerfBranch: guide.explicit must be ({b}, {', '.join(map(str, grid.shape))}) bool "
                                 f"on the level's grid, got {tuple(guide.explicit.shape)}")
            mask = ~guide.explicit if mask is None else mask & ~guide.explicit
        return mask

    def _coarse_candidates(self, guide: OccupancyGuide, grid: VoxelGrid, b: int) -> Tensor:
        if guide.probability is None:
            raise ValueError("NerfBranch: candidates='coarse' needs the coarse occupancy in the guide "
                             "(OccupancyGuide.probability, (B, X', Y', Z') float), got a guide without it")
        if guide.probability.shape[0] != b:
            raise ValueError(f"NerfBranch: guide.probability must hold {b} samples like feats, got "
                             f"{tuple(guide.probability.shape)}")
        return candidate_mask(guide.probability, guide.grid, grid, self.candidate_threshold, self.candidate_dilation)

    def _propose_at(self, candidates: Tensor, field: nn.Module, sphere: SphericalFeatures, g2c: Tensor,
                    grid: VoxelGrid, s: float, shift: Tensor | None, out: Tensor,
                    views: CameraViews | None = None) -> None:
        """``propose`` at the candidate voxels only: max over the cameras that see each one (within far;
        with ``proposal_views="image_first"`` only those of :func:`proposal_pairs`, ``views`` needed) of
        the calibrated occupancy, into out (B·V,) (amax, the rest stays 0). Per sample: its candidates in
        chunks of proposal_chunk voxel centres, each taken to all N camera frames."""
        b, n = g2c.shape[:2]
        if self.proposal_views == "image_first" and views is None:
            raise ValueError("NerfBranch: proposal_views='image_first' needs the batch's CameraViews")
        num, chunk = grid.num_voxels, self.proposal_chunk
        cams = torch.arange(n, device=out.device)
        flat_cand = candidates.reshape(b, num)  # (B, X, Y, Z) -> (B, V)
        for bi in range(b):
            vox = flat_cand[bi].nonzero(as_tuple=True)[0]  # (K,) flat candidate voxels of sample bi
            for start in range(0, int(vox.shape[0]), chunk):
                flat = vox[start:start + chunk]  # (P,)
                p = int(flat.shape[0])
                centres = grid.index_to_point(grid.unflatten(flat), out.dtype)  # (P, 3)
                p_cam = transform_points(centres.view(1, p, 3), g2c[bi].unsqueeze(1))  # (1, P, 3) x (N, 1, 4, 4) -> (N, P, 3)
                camera = (bi * n + cams).repeat_interleave(p)  # (N·P,) flat b·N + n, camera-major like p_cam
                _, inside = sphere.to_unit_flat(camera, p_cam.reshape(n * p, 3))  # (N, P, 3) -> (N·P, 3)
                inside = inside.reshape(n, p) & (p_cam[..., 2] <= self.far)  # (N·P,) -> (N, P); never beyond far
                if self.proposal_views == "image_first":
                    _, _, in_image = project_points(centres.unsqueeze(0), views.grid2img[bi:bi + 1], views.image_hw)
                    inside = proposal_pairs(inside, in_image[0])  # (1, N, P) -> (N, P)
                ni, pi = inside.nonzero(as_tuple=True)
                for s0 in range(0, int(ni.shape[0]), chunk):
                    sl = slice(s0, s0 + chunk)
                    sigma = self._evaluate(field, sphere, bi * n + ni[sl], p_cam[ni[sl], pi[sl]])
                    occ = calibrated_occupancy(sigma, s, shift).to(out.dtype)
                    out.scatter_reduce_(0, bi * num + flat[pi[sl]], occ, reduce="amax", include_self=True)

    # ------------------------------------------------------------------------------ ImplicitBranch
    def forward(self, level: int, features: Tensor, views: CameraViews, grid: VoxelGrid,
                guide: OccupancyGuide | None, targets: LevelTargets | None,
                depth: DepthDistribution | None = None) -> BranchOutput:
        """The ``ImplicitBranch`` call at model level ``level`` (one of ``level_ids``): rays through the
        targets' LiDAR pixels when targets are given (their loss in training mode), then the occupancy
        proposal on ``grid`` (no gradients). The sphere feature maps are built once and shared by both; the
        cameras' sphere geometry is worked out at the first level of a forward (``level_ids[0]``) and reused
        by the later levels of the same cameras. ``depth``: the depth cue's distribution of the same cameras,
        which a ``depth_prior`` field reads (needed then, ignored otherwise)."""
        if level not in self.level_ids:
            raise ValueError(f"NerfBranch: serves model levels {self.level_ids}, got level {level}")
        idx = self.level_ids.index(level)
        if idx == 0:  # a new forward: its cameras' geometry is made once, here, for every level
            self.geometry_cache.clear()
            if self.training and self.steps_seen is not None:
                self.steps_seen += 1
        # encoder_grad=False: the features detached (no graph back into the encoder is kept at all)
        features = features.detach() if not self.encoder_grad else scale_gradient(features,
                                                                                  self.encoder_gradient_scale())
        sphere = self.build_sphere(features, views, idx, depth)
        diagnostics = loss = None
        if targets is not None:
            diagnostics = self.forward_level(
                idx, features, views, targets.depth,
                guide=None if guide is None else guide.occupied, guide_grid=None if guide is None else guide.grid,
                grid=grid, bce_labels=targets.labels, sphere=sphere, rays_per_camera=targets.ray_budget,
                fine_labels=targets.fine_labels)
            if self.training:
                loss = self.loss(diagnostics, features.shape[0])
        with torch.no_grad():
            occupancy = self.propose(idx, features, views, grid, sphere=sphere, guide=guide).float()
            prior = None
            if self.query_prior:
                prior = self._query_prior(idx, features, views, grid, sphere, guide, occupancy)
            threshold = self.proposal_threshold(idx)
            measured = None
            if self.measure_everywhere and not self.training:
                if not self._proposes_everywhere(guide):  # else the proposal above is that evaluation already
                    occupancy_all = self.propose(idx, features, views, grid, sphere=sphere, everywhere=True).float()
                else:
                    occupancy_all = occupancy
                measured = occupancy_all >= (self.threshold if threshold is None else threshold)
            labels = None if targets is None else targets.labels
            if self.training and labels is not None:
                explicit = None if guide is None else guide.explicit
                if self.proposal_counts is not None:
                    self._track_proposals(idx, occupancy, explicit, labels)
                if loss is not None:  # the training proposals' count and precision, in the logs
                    loss.terms.update(implicit_only_stats(occupancy, explicit, labels,
                                                          self.threshold if threshold is None else threshold))
        rendered = None if diagnostics is None else RenderedDepth(
            diagnostics.ray_batch, diagnostics.ray_camera, diagnostics.ray_pixel, diagnostics.depth_pred,
            diagnostics.depth_target, diagnostics.depth_inside)
        return BranchOutput(occupancy, loss, diagnostics, threshold, measured, rendered, prior)

    def _query_prior(self, idx: int, features: Tensor, views: CameraViews, grid: VoxelGrid,
                     sphere: SphericalFeatures, guide: OccupancyGuide | None, occupancy: Tensor) -> Tensor:
        """``BranchOutput.prior``: ``occupancy`` (B, X, Y, Z) with the field's value filled in at the explicit
        voxels ``propose`` left out (skip_explicit, coarse candidates) -> (B, X, Y, Z) float. Every query of the
        level (O_exp ∪ O_imp, O_imp within the evaluated voxels) then has the field's occupancy."""
        evaluated = self._candidate_voxels(guide, grid, occupancy.shape[0])  # None = every voxel
        if evaluated is None or guide is None or guide.explicit is None:
            return occupancy
        missing = guide.explicit & ~evaluated
        extra = self.propose(idx, features, views, grid, sphere=sphere, voxels=missing).float()
        return torch.maximum(occupancy, extra)

    def encoder_gradient_scale(self) -> float:
        """The factor on the gradient L_imp sends back into the image features: 0 with ``encoder_grad=False``
        (always: the features are detached), else min(1, t / grad_warmup) at the t-th training forward (so 0
        before the first), 1 without a warm-up or outside training. The field's own parameters always get the
        full gradient. With a warm-up, one host read of the step count per level."""
        if not self.encoder_grad:
            return 0.0
        if not self.training or self.steps_seen is None:
            return 1.0
        return min(1.0, max(0.0, float(self.steps_seen - 1) / self.grad_warmup))

    def proposal_threshold(self, level_idx: int) -> Tensor | None:
        """This level's threshold on the proposal occupancy (a 0-d tensor): ``proposal_threshold`` where it is
        > 0; else, with ``proposal_precision`` > 0, ``precision_threshold`` of the tracked counts (θ until there
        are counts); else None (the model's θ)."""
        if self.fixed_threshold > 0:
            self._check_level(level_idx)
            return torch.tensor(self.fixed_threshold)
        if self.proposal_counts is None:
            return None
        return precision_threshold(self.proposal_counts[self._check_level(level_idx)], self.proposal_precision,
                                   self.threshold)

    @torch.no_grad()
    def _track_proposals(self, level_idx: int, occupancy: Tensor, explicit: Tensor | None, labels: Tensor) -> None:
        """EMA update of the level's per-bin [count, GT-occupied] of the implicit-only candidates: voxels
        outside O_exp with a labelled GT and occupancy > 0 (evaluated by the field); summed over ranks."""
        import torch.distributed as dist

        keep = (labels != 255) & (occupancy > 0)
        if explicit is not None:
            keep &= ~explicit
        k = PROPOSAL_BINS
        bins = (occupancy[keep] * k).long().clamp_(0, k - 1)
        occupied = ((labels[keep] >= 1) & (labels[keep] <= 254)).float()
        counts = torch.stack([torch.bincount(bins, minlength=k).float(),
                              torch.bincount(bins, weights=occupied, minlength=k).float()], dim=1)  # (K, 2)
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            dist.all_reduce(counts)
        counts = counts / float(occupancy.shape[0] * (dist.get_world_size() if dist.is_available()
                                                       and dist.is_initialized() else 1))  # per sample
        old = self.proposal_counts[level_idx]
        fresh = old.sum() == 0
        self.proposal_counts[level_idx] = torch.where(fresh, counts, old + PROPOSAL_MOMENTUM * (counts - old))
