"""The configuration tree: frozen dataclasses, one docstring under every field.

Defaults are the paper's SurroundOcc-nuScenes HybridOcc setting (§IV-C); presets in ``presets/*.yaml``
hold only deltas from these defaults. Constraints (ranges, choices) live in each field's metadata and are
enforced by :mod:`hybridocc.config.loader`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional


def F(default, *, ge=None, gt=None, le=None, choices=None, length=None):
    """A dataclass field with validation metadata (``ge``/``gt``/``le`` bounds apply element-wise to lists)."""
    meta = {"ge": ge, "gt": gt, "le": le, "choices": choices, "length": length}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


DATASETS = ("surroundocc", "occ3d", "semantickitti", "synthetic")


@dataclass(frozen=True)
class GridConfig:
    lo: tuple[float, float, float] = F((-50.0, -50.0, -5.0), length=3)
    """Lower corner of the finest occupancy grid (x, y, z) in metres, in the dataset's grid frame."""
    hi: tuple[float, float, float] = F((50.0, 50.0, 3.0), length=3)
    """Upper corner of the grid (x, y, z) in metres."""
    shape: tuple[int, int, int] = F((200, 200, 16), ge=1, length=3)
    """Voxels of the finest level (X, Y, Z); each coarser level halves every axis."""


@dataclass(frozen=True)
class DataConfig:
    dataset: str = F("surroundocc", choices=DATASETS)
    """Which loader: surroundocc (nuScenes infos + SurroundOcc .npy), occ3d, semantickitti, synthetic
    (the embedded benchmark, read by the same nuScenes loader)."""
    root: str = ""
    """Dataset root folder; relative info/image paths resolve against it. Overridden by ``--data``."""
    train_info: str = "nuscenes_infos_train.pkl"
    """Training infos pkl (legacy BEVFormer/SurroundOcc or mmdet3d v1 layout), relative to root."""
    val_info: str = "nuscenes_infos_val.pkl"
    """Validation infos pkl, relative to root."""
    occ_root: str = ""
    """Folder that holds the GT files when the infos carry no occ_path ('' = use occ_path as given)."""
    image_hw: Optional[tuple[int, int]] = F(None, ge=1, length=2)
    """Resize every image to (H, W) before padding; None keeps the native size (SurroundOcc: 900x1600)."""
    image_resize: str = F("stretch", choices=("stretch", "width_crop"))
    """How images reach image_hw: stretch = resize to exactly (H, W) (aspect may change); width_crop =
    FB-Occ/BEVDet: scale by W / W_src keeping the aspect ratio, then keep the bottom H rows (centred
    horizontally), e.g. 900x1600 -> 396x704 -> 256x704 (Occ3D)."""
    pad_divisor: int = F(0, ge=0)
    """Pad bottom/right with zeros to a multiple of this. 0 = the encoder's largest output stride
    (FPN levels included, e.g. 64 for C3..C5 + one extra level), so every feature level covers
    exactly the padded input; a positive value must be a multiple of that stride."""
    mean: tuple[float, float, float] = F((103.530, 116.280, 123.675), length=3)
    """Per-channel mean subtracted from 0..255 pixel values (caffe BGR order when to_rgb is False)."""
    std: tuple[float, float, float] = F((1.0, 1.0, 1.0), gt=0.0, length=3)
    """Per-channel std the pixels are divided by."""
    to_rgb: bool = False
    """Feed RGB (True) or BGR (False, the caffe / FCOS3D convention)."""
    photometric_aug: bool = True
    """Brightness/contrast/saturation/hue/channel-swap jitter on training images (SurroundOcc's)."""
    grid_mask: bool = True
    """GridMask on the training image batch inside the model, as SurroundOcc/BEVFormer (use_h, use_w,
    ratio 0.5, mode 1, no rotation, no offset); off at evaluation."""
    grid_mask_prob: float = F(0.7, ge=0.0, le=1.0)
    """Probability that a training batch is grid-masked (SurroundOcc: 0.7)."""
    train_mask_camera: bool = True
    """Occ3D: voxels outside ``mask_camera`` become the ignore label (255) in TRAINING targets, so no loss
    is taken there (FB-Occ's ignore_nonvisible=True); evaluation always scores inside the mask only.
    No effect on datasets without a camera mask."""
    cameras: tuple[str, ...] = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
    """Camera names, in this order."""
    grid: GridConfig = field(default_factory=GridConfig)
    """The finest occupancy grid."""
    num_classes: int = F(17, ge=2)
    """Model classes including class 0 = empty (nuScenes 17, Occ3D 18, SemanticKITTI 20)."""
    depth_max: float = F(60.0, gt=0.0)
    """LiDAR points farther than this (camera z-depth, metres) are not used for depth supervision."""
    num_workers: int = F(2, ge=0)
    """DataLoader worker processes."""
    max_samples: int = F(0, ge=0)
    """Use only the first N samples of each split (0 = all); for quick experiments."""
    lidar_dims: int = F(0, ge=0, le=64)
    """float32 features per point in the LiDAR .bin files (nuScenes .pcd.bin 5: x, y, z, intensity, ring;
    KITTI velodyne 4: x, y, z, remission). 0 = the infos' ``num_pts_feats`` when they carry it, else the
    dataset's own layout (5 nuScenes / synthetic, 4 SemanticKITTI). Never guessed from the file size: a
    file whose size is not a multiple of 4 x lidar_dims bytes is an error naming it."""
    fix_v1_lidar2cam: bool = False
    """mmdet3d-v1 infos converted before mmdet3d PR #2110 store lidar2cam translations as -t instead of
    -R^-1 t; such infos are refused on load unless this is true, which corrects them."""


@dataclass(frozen=True)
class BackboneConfig:
    name: str = "resnet101"
    """timm model name (features_only): resnet18/50/101, efficientnet_b7, ..."""
    out_indices: tuple[int, ...] = (2, 3, 4)
    """Backbone stages fed to the FPN (timm feature indices; (2, 3, 4) = C3..C5 of a ResNet)."""
    stem: str = F("model", choices=("model", "plain", "deep", "deep_tiered"))
    """ResNet stem (timm's ``stem_type``): model = the timm model's own (resnet18/50/101: plain; resnet10t:
    deep_tiered); plain = one 7x7 stride-2 conv to 64 channels (torchvision's); deep / deep_tiered = three 3x3
    convs (timm's -c/-d and -t stems). Timm ResNets only; pretrained weights must have the same stem."""
    frozen_stages: int = F(1, ge=-1)
    """Freeze the stem and this many stages (-1: nothing frozen)."""
    norm_eval: bool = True
    """Keep every BatchNorm frozen in eval mode (SurroundOcc does)."""
    pretrained: str = ""
    """Initialisation weights: a local checkpoint (.pth/.safetensors; timm or mmdet key layout, e.g. FCOS3D's
    r101_dcn_fcos3d_pretrain.pth, loaded into backbone + FPN), 'timm' = timm's own pretrained weights
    (downloaded by timm), '' = random init."""
    strict_load: bool = True
    """Refuse to build when the pretrained file leaves backbone tensors missing or shape-mismatched
    (neck and detector-head keys never count); false = load what fits and report the rest."""
    style: str = F("caffe", choices=("pytorch", "caffe"))
    """ResNet bottleneck stride placement: caffe = on the first 1x1 conv (mmdet/FCOS3D R101-DCN),
    pytorch = on the 3x3 conv (timm / torchvision ImageNet weights)."""
    dcn_stages: tuple[bool, ...] = F((False, False, True, True), length=4)
    """DCNv2 (modulated deformable conv, mmcv semantics) in the 3x3 convs of ResNet stages 1..4
    (SurroundOcc/FCOS3D stage_with_dcn = F, F, T, T); all false for non-ResNet backbones."""
    fpn_channels: int = F(256, ge=8)
    """FPN width (256 in the paper)."""
    num_levels: int = F(4, ge=1, le=4)
    """FPN outputs X1..X4 (coarsest first); extra levels come from stride-2 convs."""


@dataclass(frozen=True)
class TransformerConfig:
    enabled: bool = True
    """Ablation switch: False = no Transformer branch (a NeRF-only volume)."""
    embed_dims: tuple[int, ...] = F((256, 256, 128, 64), ge=8, length=4)
    """Query width per volume level V1..V4."""
    ffn_ratio: int = F(2, ge=1)
    """FFN hidden width = ratio x embed dim."""
    num_layers: tuple[int, ...] = F((6, 3, 1, 3), ge=0, length=4)
    """Spatial cross-attention layers per level (paper: 6, 3, 1, 3)."""
    num_points: tuple[int, ...] = F((8, 4, 4, 4), ge=1, length=4)
    """Deformable sampling points per level (paper: 8, 4, 4, 4)."""
    column_anchors: tuple[float, ...] = ()
    """Heights (metres, in the grid frame, inside the grid's z range) at which every query of every level also
    samples the images: the point of its own column (x, y) at each height, projected into each camera that
    sees the voxel centre, with ``num_points`` deformable points per height (BEVFormer's pillar anchors on
    SurroundOcc's voxel queries). A height at the ground shows each query where its column meets the ground in
    the image, a cue to its depth along the ray. Empty: one reference point, the voxel centre (SurroundOcc,
    the paper)."""
    depth_cue: bool = False
    """A per-pixel depth distribution (``depth_bins`` uniform bins of [0, data.depth_max), LSS / BEVDepth) on the
    finest FPN map, trained by a CE against the nearest LiDAR point of each map cell (``loss.depth_cue_weight``);
    every level's initial queries embed what it says of their voxel: the probability that the surface seen at
    the projected centre lies in front of the voxel and inside it (``hybridocc.model.transformer.depth_cue``).
    Not in the paper (false): its queries read depth along a camera ray only through the attention."""
    depth_bins: int = F(48, ge=2)
    """Bins of the depth cue's distribution."""
    num_heads: int = F(8, ge=1)
    """Attention heads."""
    sparse_conv: bool = True
    """Ablation switch: submanifold sparse 3D conv after each attention layer of the sparse levels."""
    conv_depth: tuple[int, ...] = F((2, 2, 2, 2), ge=1, le=2, length=4)
    """3x3x3 convs in each layer's conv block per level V1..V4 (dense at V1, submanifold sparse at V2..V4),
    each conv -> norm -> ReLU, one residual around the block: 2 = SurroundOcc's block, 1 = its first half.
    An architecture choice, not a speed setting: it changes the model's parameters (the demo preset has
    [2, 2, 2, 1])."""
    threshold: float = F(0.5, gt=0.0, le=1.0)
    """θ: a voxel is occupied when 1 - p_empty >= θ; children of occupied voxels become queries."""
    max_queries: tuple[int, ...] = F((0, 0, 60000, 200000), ge=0, length=4)
    """Cap on sparse queries per sample and level (0 = no cap); the most confident are kept. A guard for
    the degenerate 'everything occupied' case (e.g. untrained weights): 200k is ~2x the children of the
    occupied V3 voxels of a typical SurroundOcc-nuScenes frame."""
    cap_explicit_first: bool = True
    """When a max_queries cap binds: keep the explicit proposals first, then implicit-only voxels by score
    (False: one ranking by max(coarse occupancy, NeRF occupancy), so NeRF voxels can push explicit ones out)."""
    dropout: float = F(0.1, ge=0.0, le=1.0)
    """Dropout in attention output and FFN."""


@dataclass(frozen=True)
class ImplicitConfig:
    kind: str = "nerf"
    """Which implicit branch proposes queries and adds L_imp: a name of ``hybridocc.model.build.IMPLICIT_BRANCHES``
    (nerf: the NeRF branch, set up by ``model.nerf``) or none (no implicit branch). Checked against that table
    when the model is built, so a branch added to it needs no schema change; such a branch takes its settings
    from the config in its own ``from_config``. ``model.nerf.enabled=false`` is the same as none; with a kind
    other than nerf or none it is refused as contradictory."""


@dataclass(frozen=True)
class NerfConfig:
    enabled: bool = True
    """Ablation switch: False = no NeRF branch (no implicit proposals, no L_imp), the same as
    ``model.implicit.kind=none`` (refused with another kind than nerf or none)."""
    field: str = F("resnet", choices=("resnet", "tiny"))
    """Density field: SceneRF ResnetFC (512 wide, 3 blocks) or Instant-NGP-style tiny MLP."""
    width: int = F(512, ge=8)
    """Field width (tiny: typically 64)."""
    num_blocks: int = F(3, ge=1)
    """ResNet blocks (resnet) / hidden layers (tiny)."""
    pe_freqs: int = F(6, ge=0)
    """Positional-encoding frequencies (pi * 2^k, k < pe_freqs)."""
    sampler: str = F("occupancy_aware", choices=("occupancy_aware", "probabilistic", "hierarchical", "uniform"))
    """Ray sampler (paper ablation, Table V)."""
    points_per_ray: int = F(32, ge=2)
    """Samples kept per ray (16/32/64 in the ablation; hierarchical uses it per pass)."""
    num_candidates: int = F(128, ge=2)
    """Uniform candidates per ray before occupancy-aware selection."""
    rays_per_camera: int = F(512, ge=1)
    """Training rays per camera, drawn among pixels with LiDAR depth."""
    near: float = F(0.5, gt=0.0)
    """Ray start (camera z-depth, metres)."""
    far: float = F(72.0, gt=0.0)
    """Ray end (camera z-depth, metres). Must reach the grid's farthest corner from the grid-frame origin
    (70.9 m for the 100x100x8 m nuScenes grid; checked at build); voxels beyond far are never proposed."""
    margin_deg: tuple[float, float] = F((8.0, 20.0), ge=0.0, length=2)
    """Spherical-grid FOV extension (vertical, horizontal) in degrees on each side (SceneRF)."""
    bce_voxels: int = F(4096, ge=2)
    """Voxels per sample and level for the occupancy BCE (half occupied, half empty)."""
    shared_field: bool = False
    """One field for all levels instead of one per level."""
    intervals: str = F("strata", choices=("previous", "next", "strata"))
    """Rendering δ_i: strata = the length of ray the sample stands for (its candidate's stratum, the
    guide-empty strata the occupancy-aware choice skipped count as free space; samplers that skip none
    render with previous); previous = t_i - t_{i-1}, δ_1 from the ray origin (the paper, SceneRF); next =
    NeRF's forward difference with a 1e10 last interval. The default is chosen on paired seeds
    (docs/performance.md); the paper's is previous."""
    pe_space: str = F("metric", choices=("metric", "far"))
    """Positional encoding on camera-frame metres (SceneRF: periods 2 m .. 6.25 cm) or on metres / far."""
    calibrate: bool = True
    """Shift the proposal occupancy's log-odds from the BCE's ~50/50 occupied/empty sample to the level's
    true occupied fraction (EMAs over training) before θ, so that O_imp is not biased to 'occupied'."""
    sphere_unet: bool = True
    """SceneRF-style small U-Net over each level's sphere maps (fills the margins beyond the image); False
    = zero features and a validity channel there."""
    sphere_unet_width: int = F(64, ge=0)
    """Width w of the sphere U-Net's first stage (2w in the two stride-2 stages); 0 = max(8, C) with C the
    FPN width (the U-Net's own default, 256 on nuScenes). Default 64 by cost: at nuScenes scale
    (6 sphere maps of 166x324 at V4) w = 256 takes 42 s of a 142 s CPU forward, w = 64 5.2 s; the paper gives
    no width (SceneRF's decoder is a MonoScene U-Net on EfficientNet taps). Presets whose FPN is 64 wide
    (synthetic) get the same U-Net either way."""
    sphere_unet_stride: int = F(2, choices=(1, 2))
    """1: the sphere U-Net runs on the full-resolution sphere maps; 2: on half-resolution maps (its first
    conv has stride 2), its output upsampled bilinearly and added to the full-resolution maps. Default 2 by
    cost: at nuScenes scale (6 maps of 166x324 at V4, width 64) the V4 U-Net 3.6 s -> 1.2 s fp32,
    2.2 s -> 0.8 s bf16 (CPU, docs/performance.md); the margin it fills is ~60 map columns wide, so the coarser U-Net
    still reaches across it. Not quality-checked at nuScenes scale (no data here; the synthetic preset runs
    without the U-Net). A checkpoint or run folder whose stored config lacks this key loads with 1, its
    architecture."""
    proposals: str = F("fast", choices=("paper", "fast"))
    """Where and in which cameras the implicit proposal evaluates the density field at V2..V4 (its largest
    inference cost). paper = every voxel centre in every camera whose extended field of view (image + the
    sphere margin) holds it, fused by max over the cameras (the paper's evaluation). fast = only the children
    of V_{l-1} voxels with coarse occupancy 1 - p_empty >= 0.1 (well below θ, so the uncertain coarse voxels
    are searched too), minus the explicit proposals O_exp (queries whatever the field says), each in the
    cameras whose image holds its projection (the margin cameras only for a voxel that no image sees);
    occupancy 0 at the voxels left out. fast cannot recover an object the coarse level misses entirely, and
    the proposal volume is 0 at O_exp, which only matters for the ranking among explicit voxels when a
    max_queries cap binds on them alone. Default fast by measurement, part by part
    (benchmarks/bench_candidates.py, 3 trained synthetic seeds, 40 val scenes each; docs/DESIGN_NOTES.md):
    the coarse candidates against every voxel (SC IoU / mIoU within 1e-4, 0.5-0.7x the proposal time), no
    dilation of them against one voxel (within 3e-4 / 1e-4, 0.41-0.45x the field evaluations) and the image
    cameras against every camera (within 1e-4, 0.63x the field evaluations; nuScenes V4 0.64x). What each
    name sets: ``hybridocc.model.nerf.branch.PROPOSAL_MODES``."""
    levels: tuple[int, ...] = F((2, 3, 4), ge=2, le=4)
    """Model levels (2 = V2 .. 4 = V4) the NeRF branch serves, coarse to fine (the paper: V2, V3, V4). A level
    left out gets no implicit proposals and no L_imp term."""
    bce_target: str = F("any", choices=("any", "fraction"))
    """Target of the occupancy BCE at a sampled voxel of level l: any = the level's own label (occupied when any
    finest-level voxel inside it is: the label pyramid, as the paper's multi-scale supervision); fraction = the
    fraction of the finest-level voxels inside it that are occupied (ignored ones left out). At coarse levels
    any calls most of the free space on LiDAR rays occupied, against what the depth loss teaches there."""
    field_init: str = F("kaiming", choices=("kaiming", "half", "small"))
    """Initialisation of the density field's output layer: kaiming (as its hidden layers), half (its weights
    scaled by 0.5) or small (scaled by 1e-2: the field starts near its constant density). The scale bounds
    L_imp's gradient into the image encoder at the first step: with kaiming it is up to several times L_exp's,
    with half about as large (docs/performance.md)."""
    grad_warmup: int = F(0, ge=0)
    """0 = L_imp's full gradient reaches the image encoder from the first step (the paper). N > 0: the gradient
    that flows from the NeRF branch back into the image features is scaled by min(1, t / N) at training step t
    (0 at the first step), the field's own parameters getting the full gradient: a fresh field's large random
    densities do not pull the encoder at several times the semantic loss's strength."""
    depth_outside: str = F("drop", choices=("keep", "drop"))
    """LiDAR rays whose hit lies outside the voxel grid: keep = supervised like the others (the grid has no
    occupancy beyond its bounds, so rendering teaches a surface at its edge); drop = left out of SILog."""
    proposal_precision: float = F(0.0, ge=0.0, le=0.99)
    """0 = O_imp = occupancy >= θ (the paper). p > 0: each level's implicit threshold is the lowest of 20 bins in
    [0, 1] at which the implicit-only proposals (those not already in O_exp) had precision >= p against the
    level's labels over training (EMAs of per-bin counts, kept in the checkpoint; θ until counts exist)."""
    proposal_threshold: float = F(0.0, ge=0.0, le=1.0)
    """0 = O_imp = occupancy >= θ (the paper). t > 0: O_imp = occupancy >= t at every level the branch serves,
    in training and evaluation (θ still selects O_exp): a lower t proposes more of the voxels whose coarse parent
    was predicted empty, at a lower precision. Not with ``proposal_precision`` (which sets its own threshold)."""
    oracle: str = F("none", choices=("none", "gt", "degraded"))
    """What O_imp enters the query union as, at the levels the branch serves (the branch still runs and trains
    its loss as usual; only the union's mask and its cap score change): none = the branch's own proposal (the
    paper); gt = the level's GT occupancy (labels 1..254 of the batch's label pyramid): the upper bound of what
    the implicit proposals can add; degraded = that GT occupancy with misses and false positives drawn so that
    its expected recall / precision are oracle_recall / oracle_precision (seeded: repeatable in eval). Needs
    the Transformer branch and batches with labels, in eval too."""
    oracle_recall: tuple[float, float, float] = F((0.86, 0.80, 0.56), gt=0.0, le=1.0, length=3)
    """oracle=degraded: the expected recall of the degraded GT at V2, V3, V4 (each GT-occupied voxel is kept
    with this probability)."""
    oracle_precision: tuple[float, float, float] = F((0.89, 0.80, 0.80), gt=0.0, le=1.0, length=3)
    """oracle=degraded: its expected precision at V2, V3, V4: round(kept * (1 - p) / p) false positives are
    drawn uniformly among the GT-empty voxels of the sample's level (all of them if fewer)."""
    encoder_grad: bool = True
    """True = L_imp's gradient reaches the image encoder (the paper). False = the branch reads the image
    features detached: L_imp trains the field (and the sphere U-Net) only, never the encoder."""
    query_prior: bool = False
    """False = the branch's occupancy only selects queries (the paper). True = every query of a level the branch
    serves also starts from it: its voxel's fused NeRF occupancy (the field's value there, also at the explicit
    voxels that the fast proposal mode does not evaluate; detached) enters the query's initial embedding through
    a small MLP, beside the parent feature and the position embedding. The field is trained on LiDAR depth,
    the Transformer's classifier only on voxel labels: this hands the classifier the field's depth cue along the
    camera rays. Needs the Transformer branch and an implicit branch."""
    depth_prior: bool = False
    """False = the density field reads the sphere maps' image features and the point's positional encoding (the
    paper, SceneRF). True = it also reads, at each point, what the depth cue's distribution
    (``model.transformer.depth_cue``, needed) of the point's camera says at the pixel the point projects to: the
    probability that the surface seen there lies in front of the point's depth, that it lies in the point's depth
    bin, and whether the image sees the point (3 more feature inputs; the distribution detached, so that only the
    cue's CE trains it; without the Transformer, which holds the cue, not read). The cue is trained on every
    LiDAR cell of the finest map, the field's depth only on the branch's rays: this hands the field the denser
    depth evidence."""
    train_proposals: bool = True
    """True = the implicit proposals join the query set in training as in eval (the paper). False = in training
    only the explicit proposals (children of occupied coarse voxels) are queries; eval adds O_imp as usual. The
    branch's loss trains either way."""


@dataclass(frozen=True)
class SurroundOccConfig:
    embed_dims: tuple[int, ...] = F((512, 256, 128), ge=8, length=3)
    """Query width of the three attention levels, coarse (25x25x2) -> fine (100x100x8)."""
    num_layers: tuple[int, ...] = F((6, 3, 1), ge=1, length=3)
    """Encoder layers per level, coarse -> fine."""
    num_points: tuple[int, ...] = F((8, 4, 2), ge=1, length=3)
    """Deformable points per level, coarse -> fine."""
    decoder_dims: tuple[int, ...] = F((256, 128, 64, 32), ge=8, length=4)
    """3D decoder output widths at the four volume scales, coarse -> fine."""


@dataclass(frozen=True)
class ModelConfig:
    arch: str = F("hybridocc", choices=("hybridocc", "surroundocc"))
    """hybridocc (this paper) or surroundocc (the dense baseline built from the same parts)."""
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    """Image backbone + FPN."""
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    """Transformer branch (coarse-to-fine SCA over dense / sparse voxel queries)."""
    implicit: ImplicitConfig = field(default_factory=ImplicitConfig)
    """Which implicit branch the model has (nerf or none)."""
    nerf: NerfConfig = field(default_factory=NerfConfig)
    """NeRF branch (depth rendering, occupancy-aware sampling, implicit proposals); its oracle / oracle_recall
    / oracle_precision / train_proposals keys set the hybrid union, whichever implicit branch it has."""
    surroundocc: SurroundOccConfig = field(default_factory=SurroundOccConfig)
    """Settings of the SurroundOcc baseline (used when arch = surroundocc)."""


@dataclass(frozen=True)
class LossConfig:
    level_decay: float = F(0.5, gt=0.0, le=1.0)
    """α_l = decay^(L - l): 0.125, 0.25, 0.5, 1.0 coarse -> fine."""
    beta_imp: float = F(0.5, ge=0.0)
    """β in L = L_exp + β L_imp."""
    scal: bool = False
    """Add SurroundOcc/MonoScene geo_scal + sem_scal to every level's CE."""
    silog_lambda: float = F(0.85, ge=0.0, le=1.0)
    """λ of the SILog depth loss."""
    depth_weight: float = F(1.0, ge=0.0)
    """Weight of SILog inside L_imp."""
    bce_weight: float = F(1.0, ge=0.0)
    """Weight of the occupancy BCE inside L_imp."""
    free_space_weight: float = F(0.0, ge=0.0)
    """Weight inside L_imp of a BCE that labels the NeRF ray samples in front of the LiDAR hit empty (0 = the
    paper's L_imp: BCE at voxel centres + SILog only)."""
    surface_weight: float = F(0.0, ge=0.0)
    """Weight inside L_imp of -log(opacity a NeRF ray has accumulated by (1 + ray_margin) x its LiDAR depth), on
    the rays whose hit lies inside the grid: the ray must stop at the hit (0 = the paper's L_imp)."""
    ray_margin: float = F(0.05, ge=0.0, le=0.95)
    """Relative margin of those two terms: free space before (1 - m) x LiDAR depth, opaque by (1 + m) x."""
    depth_cue_weight: float = F(1.0, ge=0.0)
    """Weight of the depth cue's CE on its depth bins (``model.transformer.depth_cue``), a term of L beside L_exp
    and β L_imp."""
    empty_weight: float = F(1.0, gt=0.0)
    """CE weight of class 0 (empty); others 1. 1.0 = unweighted CE as in SurroundOcc."""
    class_weights: str = F("none", choices=("none", "semantickitti"))
    """CE class weights: none (SurroundOcc), or semantickitti = 1 / ln(f_c + 0.001) from MonoScene's
    SemanticKITTI class frequencies (MonoScene / VoxFormer / OccFormer); multiplied by empty_weight."""


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = F(24, ge=1)
    """Training epochs (paper: 24 nuScenes, 30 SemanticKITTI)."""
    max_steps: int = F(0, ge=0)
    """Stop after this many optimizer steps (0 = epochs decide)."""
    batch_size: int = F(1, ge=1)
    """Samples per process per step (paper: 4 GPUs x 1)."""
    accumulate: int = F(1, ge=1)
    """Gradient-accumulation micro-batches per optimizer step."""
    lr: float = F(2e-4, gt=0.0)
    """AdamW learning rate."""
    weight_decay: float = F(0.01, ge=0.0)
    """AdamW weight decay."""
    backbone_lr_mult: float = F(0.1, ge=0.0)
    """Learning-rate multiplier of the image backbone."""
    warmup_steps: int = F(500, ge=0)
    """Linear warm-up steps from lr * warmup_ratio."""
    warmup_ratio: float = F(1.0 / 3.0, ge=0.0, le=1.0)
    """Starting fraction of lr during warm-up."""
    min_lr_ratio: float = F(1e-3, ge=0.0, le=1.0)
    """Cosine schedule floor as a fraction of lr."""
    grad_clip: float = F(35.0, ge=0.0)
    """Max L2 gradient norm (0 = no clipping)."""
    bf16: bool = False
    """bfloat16 autocast for the forward pass (with a channels_last backbone). On GPUs the usual choice; on
    CPUs a step is about as fast as in fp32 (the backbone's conv weight gradients run in fp32, docs/performance.md)."""
    seed: int = F(0, ge=0, le=2**32 - 1)
    """Seed of every RNG (python, numpy, torch, sampler)."""
    log_every: int = F(10, ge=1)
    """Steps between log records."""
    val_every: int = F(0, ge=0)
    """Steps between validations (0 = once per epoch)."""
    ckpt_every: int = F(0, ge=0)
    """Steps between checkpoints (0 = once per epoch)."""
    keep_last: int = F(3, ge=1)
    """Checkpoints kept in the run folder."""
    max_nonfinite: int = F(5, ge=1)
    """Stop after this many consecutive steps with a non-finite loss or gradient."""
    deterministic: bool = False
    """torch.use_deterministic_algorithms (CPU exact-resume tests use it)."""
    threads: int = F(0, ge=0)
    """torch intra-op threads per process (0 = torch default)."""
    check_samples: int = F(4, ge=0)
    """Run the quick checks of ``hybridocc check-data`` on the first N training samples before training
    starts and refuse to start on an error (0 = off)."""


@dataclass(frozen=True)
class EvalConfig:
    metric: str = F("ssc", choices=("ssc", "occ3d"))
    """ssc: SC IoU + SSC mIoU (SurroundOcc/SemanticKITTI); occ3d: camera-mask mIoU."""
    max_samples: int = F(0, ge=0)
    """Evaluate at most this many samples (0 = all)."""
    bf16: bool = False
    """bfloat16 autocast for the inference forward of eval / predict (and channels_last backbone); metrics
    and the argmax labels are read as usual."""
    occupancy_threshold: Optional[float] = F(None, gt=0.0, le=1.0)
    """The rule that turns the finest level's logits into labels, in eval, predict and the demo's report.
    null: the argmax over all classes, empty included (the paper's and SurroundOcc's rule). τ: a voxel is
    occupied where its occupancy 1 - p_empty is at least τ, and then takes the argmax of the non-empty
    classes: a lower τ predicts more occupied voxels (recall for precision). The coarse levels' pruning
    keeps its own threshold, ``model.transformer.threshold`` (θ)."""


@dataclass(frozen=True)
class RuntimeConfig:
    """How the model is computed, never what: memory chunking, kernels, memory layout and activation
    checkpointing. Each setting keeps the model and its parameters and gives the same values up to
    floating-point rounding; set them for the machine (memory, GPU)."""

    conv_backend: str = F("auto", choices=("auto", "spconv", "torch"))
    """Sparse 3D conv implementation of the Transformer branch: auto = spconv for CUDA float32 / float16
    tensors when a CUDA build of spconv is installed, the pure-PyTorch rulebook everywhere else (CPU, bf16,
    no spconv); spconv / torch force one of them (torch e.g. on a GPU the spconv wheel has no kernels for)."""
    query_chunk: int = F(32768, ge=256)
    """Voxel queries per deformable-attention chunk (bounds the attention's memory)."""
    proposal_chunk: int = F(65536, ge=256)
    """Voxel centres (and field points) per density-field call when the NeRF branch evaluates its implicit
    proposals (bounds that evaluation's memory)."""
    infer_chunk_mpix: float = F(2.0, ge=0)
    """Inference (eval mode, no autograd): images go through backbone + FPN in chunks of at most this many
    megapixels (at least one image), into preallocated outputs: the same values with one chunk's
    intermediate maps in memory (nuScenes 6 x 928x1600: one camera at a time, peak RSS of the encoder
    2.90 -> 1.92 GiB, no slower; the demo's 96x160 cameras stay in one batch). 0 = all at once."""
    channels_last: bool = True
    """Run the backbone in channels_last memory format: oneDNN's and cuDNN's fast layout, in float32 too (the
    nuScenes R101-DCN forward at 928x1600 on this project's 2-core CPU: 8.0 s -> 6.3 s per image; the demo's
    ResNet-18 level). false = contiguous NCHW; train.bf16 / eval.bf16 switch it on in any case."""
    checkpoint_backbone: bool = False
    """Activation checkpointing of the backbone stages in training: only each block's (residual unit's)
    input is kept and its activations are recomputed in backward, one block at a time (less memory at
    paper scale, ~1 extra backbone forward per step)."""
    checkpoint_transformer: bool = False
    """Activation checkpointing of every SCA layer (attention + sparse conv + FFN) in training, also in the
    surroundocc baseline's levels: recomputed in backward instead of kept (same gradients, less memory)."""


@dataclass(frozen=True)
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    """Dataset, image pipeline and occupancy grid."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """Architecture."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Training objective."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Optimisation, schedule, checkpoints."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Evaluation protocol."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """How the model is computed on this machine (chunking, kernels, memory layout, activation checkpointing)."""
