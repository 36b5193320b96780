"""Typed model outputs and the implicit-branch protocol.

One ``LevelOutput`` per volume level V1..V4 (coarse -> fine), same index everywhere: level l holds its
prediction (query set + logits), its explicit / implicit proposals and their counts, the implicit
branch's loss terms and diagnostics. Fields a level does not have are None (V1 has no proposals; the
no-Transformer ablation predicts V4 only).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import torch
from torch import Tensor

from hybridocc.geometry import CameraViews, VoxelGrid
from hybridocc.model.transformer.queries import QuerySet


@dataclass
class LevelPrediction:
    """Semantic logits of one volume level at its query voxels; unselected voxels are empty."""

    queries: QuerySet
    logits: Tensor
    """(M, num_classes) at ``queries``."""

    @property
    def grid(self) -> VoxelGrid:
        return self.queries.grid

    def occupancy(self) -> Tensor:
        """(M,) class-agnostic occupancy 1 - p_empty, at least float32 (also under bf16 autocast)."""
        return 1.0 - self.logits.softmax(-1, dtype=torch.promote_types(self.logits.dtype, torch.float32))[:, 0]

    def occupancy_dense(self) -> Tensor:
        """(B, X, Y, Z) float, 0 where no query."""
        return self.queries.scatter_dense(self.occupancy().detach().float(), 0.0)

    def labels(self, occupancy_threshold: float | None = None) -> Tensor:
        """(M,) int64 labels at the queries. ``occupancy_threshold`` None: the argmax over all classes (the
        paper's and SurroundOcc's rule); τ: empty (0) where the occupancy 1 - p_empty is below τ, else the
        argmax over the non-empty classes 1..C-1."""
        logits = self.logits.detach()
        if occupancy_threshold is None:
            return logits.argmax(-1)
        if not 0.0 < occupancy_threshold <= 1.0:
            raise ValueError(f"occupancy_threshold must lie in (0, 1], got {occupancy_threshold}")
        occupied = self.occupancy().detach() >= occupancy_threshold
        return torch.where(occupied, logits[:, 1:].argmax(-1) + 1, torch.zeros_like(occupied, dtype=torch.int64))

    def labels_dense(self, occupancy_threshold: float | None = None) -> Tensor:
        """(B, X, Y, Z) int64 :meth:`labels`, 0 (empty) where no query."""
        return self.queries.scatter_dense(self.labels(occupancy_threshold), 0)


@dataclass
class ProposalStats:
    """Query proposal counts of a sparse level, summed over the batch.

    The model stores the two mask counts as 0-d device tensors (``explicit_count``, ``implicit_count``:
    the sums are queued on the device and nothing waits for them), so that a forward pass does not stop
    for a GPU -> CPU copy at every level; reading ``explicit`` / ``implicit`` converts to int then (one
    sync per read). Plain ints are accepted as well."""

    explicit_count: Tensor | int
    """|O_exp|: children of coarse voxels with occupancy >= θ (0-d integer tensor or int)."""
    implicit_count: Tensor | int
    """|O_imp|: implicit-branch occupancy >= θ (0-d integer tensor or int)."""
    selected: int
    """|Q_l,s| after the union (and the optional cap)."""
    total: int
    """Voxels of the level over the batch."""

    def __post_init__(self) -> None:
        for name in ("explicit_count", "implicit_count"):
            v = getattr(self, name)
            if isinstance(v, Tensor) and (v.ndim != 0 or v.is_floating_point() or v.is_complex()):
                raise ValueError(f"ProposalStats.{name}: expected an int or a 0-d integer tensor, got "
                                 f"{v.dtype} {tuple(v.shape)}")

    @property
    def explicit(self) -> int:
        """|O_exp| as an int (reads the device count: a sync on GPU)."""
        return int(self.explicit_count)

    @property
    def implicit(self) -> int:
        """|O_imp| as an int (reads the device count: a sync on GPU)."""
        return int(self.implicit_count)


# ------------------------------------------------------------------------------ implicit branch
@dataclass
class OccupancyGuide:
    """Occupancy of the coarser level that guides an implicit branch (the occupancy-aware sampler reads
    ``occupied``; the NeRF branch's ``candidates=coarse`` proposal reads ``probability``)."""

    occupied: Tensor
    """(B, X', Y', Z') bool on ``grid``: the coarse voxels with occupancy >= θ."""
    grid: VoxelGrid
    probability: Tensor | None = None
    """(B, X', Y', Z') float occupancy of the coarse level on ``grid`` (1 - p_empty of the Transformer
    level, 0 where it had no query; or the previous level's implicit occupancy in the no-Transformer
    ablation), None where the caller has none."""
    explicit: Tensor | None = None
    """(B, X, Y, Z) bool on the level's own (finer) grid: the voxels already in the query set Q_l,s whatever
    the implicit branch says (O_exp, the children of ``occupied`` in the hybrid model). The NeRF branch's
    ``skip_explicit`` leaves them out of its proposal. None where there is none (the no-Transformer
    ablation, whose queries are the implicit proposals alone)."""

    def __post_init__(self) -> None:
        want = tuple(self.grid.shape)
        if not isinstance(self.occupied, Tensor) or self.occupied.dtype != torch.bool or self.occupied.ndim != 4 \
                or tuple(self.occupied.shape[1:]) != want:
            got = (f"{self.occupied.dtype} {tuple(self.occupied.shape)}" if isinstance(self.occupied, Tensor)
                   else type(self.occupied).__name__)
            raise ValueError(f"OccupancyGuide.occupied: expected a (B, {want[0]}, {want[1]}, {want[2]}) bool tensor "
                             f"on its grid, got {got}")
        p = self.probability
        if p is not None and (not isinstance(p, Tensor) or not p.is_floating_point()
                              or tuple(p.shape) != tuple(self.occupied.shape)):
            got = f"{p.dtype} {tuple(p.shape)}" if isinstance(p, Tensor) else type(p).__name__
            raise ValueError(f"OccupancyGuide.probability: expected a float tensor shaped like occupied "
                             f"{tuple(self.occupied.shape)}, got {got}")
        e = self.explicit
        if e is not None and (not isinstance(e, Tensor) or e.dtype != torch.bool or e.ndim != 4
                              or e.shape[0] != self.occupied.shape[0]
                              or any(f % c for f, c in zip(e.shape[1:], want))):
            got = f"{e.dtype} {tuple(e.shape)}" if isinstance(e, Tensor) else type(e).__name__
            raise ValueError(f"OccupancyGuide.explicit: expected a ({self.occupied.shape[0]}, X, Y, Z) bool tensor on "
                             f"the level's grid (a multiple of the coarse {want}), got {got}")


@dataclass
class LevelTargets:
    """Supervision of one level for an implicit branch (training only)."""

    labels: Tensor | None
    """(B, X, Y, Z) int64 labels of this level (the batch's label pyramid), None without ground truth."""
    depth: Tensor
    """(B, N, H, W) sparse LiDAR z-depth at input pixels, 0 where none."""
    ray_budget: int | None = None
    """Rays per camera a ray-based branch draws from ``depth`` (None: its own setting)."""
    fine_labels: Tensor | None = None
    """(B, X_L, Y_L, Z_L) int64 labels of the finest level (the batch's last label level), None without them."""


@dataclass
class BranchLoss:
    """An implicit branch's loss at one level."""

    value: Tensor
    """Scalar with gradients: the level's weighted sum of its terms (the criterion applies α_l and β)."""
    terms: dict[str, Tensor]
    """Named detached parts for the logs (e.g. silog, bce); the criterion logs them as ``<name>_<l+1>``."""


@dataclass
class RenderedDepth:
    """Depth an implicit branch rendered along R rays through input-image pixels (the rays it was given
    depth targets for), against the LiDAR depth at those pixels."""

    ray_batch: Tensor
    """(R,) long batch element of each ray."""
    ray_camera: Tensor
    """(R,) long camera index of each ray."""
    ray_pixel: Tensor
    """(R, 2) float pixel centre (u, v) of each ray in the input (padded) image."""
    depth_pred: Tensor
    """(R,) float rendered camera z-depth (metres)."""
    depth_target: Tensor
    """(R,) float LiDAR z-depth at the ray's pixel (metres)."""
    depth_inside: Tensor | None = None
    """(R,) bool: the ray's LiDAR hit lies inside the voxel grid; None = not known."""


@dataclass
class BranchOutput:
    """What an implicit branch returns for one level."""

    occupancy: Tensor
    """(B, X, Y, Z) float in [0, 1], detached: the proposal score; voxels with >= θ join O_imp."""
    loss: BranchLoss | None = None
    """Training loss at this level, None at inference (or without targets)."""
    diagnostics: Any = None
    """Branch-specific record for pictures and tests (e.g. ``NerfLevelOutput``), None if none."""
    threshold: Tensor | None = None
    """0-d float: the level's threshold on ``occupancy`` for O_imp (a calibrated one), None = the model's θ."""
    measured: Tensor | None = None
    """(B, X, Y, Z) bool: O_imp of the branch evaluated at every voxel whatever its speed switches (to measure
    the implicit proposals alone; evaluation only), None unless the branch was asked for it."""
    rendered: RenderedDepth | None = None
    """The depth the branch rendered at this level (a ray-rendering branch given depth targets), else None."""
    prior: Tensor | None = None
    """(B, X, Y, Z) float in [0, 1], detached: the branch's occupancy at every voxel the level can query (O_exp and
    every voxel ``occupancy`` covers), the queries' prior feature (``model.nerf.query_prior``); None unless asked."""


class ImplicitBranch(Protocol):
    """An implicit branch (paper §III-C; the NeRF branch is one): per level l, image features and the
    cameras -> an occupancy proposal on the level's grid, its own loss terms and diagnostics.

    ``branch(level, features, views, grid, guide, targets) -> BranchOutput`` with level the model level
    index (0 = V1), features (B, N, C, h_l, w_l) the FPN map X_l, ``views`` the batch's CameraViews,
    grid the level's VoxelGrid, guide the coarser level's OccupancyGuide (None at the first implicit
    level or when there is none), targets the level's LevelTargets when training (or when the caller
    asks for diagnostics), else None. Loss terms only in training mode.

    ``level_ids``: the model levels it serves. ``needs_depth``: whether it reads ``LevelTargets.depth``
    (LiDAR depth): the datasets load LiDAR for it where loading is optional (a class attribute, read before
    anything is built, ``hybridocc.model.build.branch_needs_depth``). ``depth_range``: (near, far) camera
    z-depth in metres of the rays it renders through the pixels with a depth target in that range (it then
    returns ``BranchOutput.rendered``), None for a branch that renders no depth.

    ``from_config(cfg, feat_channels, grid)``: the branch built from the Config (its own section, the
    training losses' weights, ...), feat_channels the C of the FPN maps, grid the finest VoxelGrid; bad
    settings are refused with a ValueError naming the config key. ``hybridocc.model.build`` calls it for the
    class that ``model.implicit.kind`` names in ``IMPLICIT_BRANCHES``.
    """

    level_ids: tuple[int, ...]
    needs_depth: ClassVar[bool]
    depth_range: tuple[float, float] | None

    @classmethod
    def from_config(cls, cfg: Any, feat_channels: int, grid: VoxelGrid) -> "ImplicitBranch": ...

    def __call__(self, level: int, features: Tensor, views: CameraViews, grid: VoxelGrid,
                 guide: OccupancyGuide | None, targets: LevelTargets | None) -> BranchOutput: ...


# ------------------------------------------------------------------------------------ per level
@dataclass
class LevelOutput:
    """Everything the model computed at one volume level."""

    prediction: LevelPrediction | None = None
    """Query set + logits; None where the configuration predicts nothing at this level."""
    explicit: Tensor | None = None
    """(B, X, Y, Z) bool O_exp (children of occupied coarse voxels), None at V1 / without Transformer."""
    implicit: Tensor | None = None
    """(B, X, Y, Z) float implicit-branch occupancy (detached), None where no branch ran."""
    implicit_mask: Tensor | None = None
    """(B, X, Y, Z) bool O_imp (implicit occupancy >= θ), None where no branch ran."""
    stats: ProposalStats | None = None
    """Proposal counts, None at V1."""
    branch_loss: BranchLoss | None = None
    """The implicit branch's loss terms at this level (training), None otherwise."""
    diagnostics: Any = None
    """The implicit branch's diagnostics at this level (e.g. ``NerfLevelOutput``), None otherwise."""
    implicit_measured: Tensor | None = None
    """(B, X, Y, Z) bool ``BranchOutput.measured`` (the implicit proposals alone, at every voxel), or None."""
    rendered: RenderedDepth | None = None
    """``BranchOutput.rendered``: the depth the implicit branch rendered at this level, or None."""

    @property
    def queries(self) -> QuerySet | None:
        return None if self.prediction is None else self.prediction.queries


@dataclass
class DepthDistribution:
    """The per-pixel depth distribution of the depth cue (``model.transformer.depth_cue``)."""

    logits: Tensor
    """(B, N, D, h, w) logits over D uniform bins of [0, far) on the finest FPN map."""
    far: float
    """The bins' far end (metres, camera z-depth)."""


@dataclass
class HybridOccOutput:
    levels: list[LevelOutput] = field(default_factory=list)
    """V1..V4 (coarse -> fine), one entry per level."""
    depth: DepthDistribution | None = None
    """The depth cue's distribution (its CE is a criterion term), None without the cue."""

    @property
    def predictions(self) -> list[LevelPrediction | None]:
        """The per-level predictions (None where a level predicts nothing)."""
        return [lv.prediction for lv in self.levels]

    def final(self) -> LevelPrediction:
        for level in reversed(self.levels):
            if level.prediction is not None:
                return level.prediction
        raise ValueError("HybridOccOutput has no predicted level")

    def labels(self, occupancy_threshold: float | None = None) -> Tensor:
        """(B, X, Y, Z) int64 prediction on the finest grid (``occupancy_threshold``: see
        :meth:`LevelPrediction.labels`; ``eval.occupancy_threshold``)."""
        return self.final().labels_dense(occupancy_threshold)


def dense_prediction(logits: Tensor, grid: VoxelGrid) -> LevelPrediction:
    """Wrap dense logits (B, C, X, Y, Z) as a LevelPrediction over every voxel."""
    b, c = logits.shape[:2]
    qs = QuerySet.dense(grid, b, logits.device)
    return LevelPrediction(qs, logits.permute(0, 2, 3, 4, 1).reshape(-1, c))  # (B, X, Y, Z, C) -> (B·X·Y·Z, C)
