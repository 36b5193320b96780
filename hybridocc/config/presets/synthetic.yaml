# CPU demo on the embedded synthetic benchmark (`hybridocc synth`): 6 cameras at 90x160 (padded to
# 96x160), 64x64x8 grid at 0.8 m, a small ResNet-18 + FPN(64), light transformer and tiny NeRF field.
data:
  dataset: synthetic
  root: runs/demo/data
  train_info: infos_train.pkl
  val_info: infos_val.pkl
  mean: [123.675, 116.28, 103.53]
  std: [58.395, 57.12, 57.375]
  to_rgb: true
  photometric_aug: false
  grid_mask: false
  num_workers: 1
  depth_max: 40.0
  grid:
    lo: [-25.6, -25.6, -2.4]
    hi: [25.6, 25.6, 4.0]
    shape: [64, 64, 8]
model:
  backbone:
    name: resnet18  # preset demo (`make demo`, the tables) has timm's resnet10t with stem=plain instead
    out_indices: [1, 2, 3, 4]  # preset demo: [1, 2, 3], the paper's 3 backbone levels + an FPN one
    frozen_stages: -1
    norm_eval: false
    style: pytorch
    dcn_stages: [false, false, false, false]
    fpn_channels: 64
  transformer:
    embed_dims: [64, 64, 48, 32]
    num_layers: [2, 1, 1, 1]  # preset demo: [2, 1, 2, 2], and conv_depth [2, 2, 2, 1] (one sparse conv per block at V4)
    num_points: [4, 4, 4, 2]
    num_heads: 4
    dropout: 0.0
  nerf:
    field: tiny
    width: 64
    num_blocks: 2
    rays_per_camera: 96  # preset demo: 64
    num_candidates: 64
    points_per_ray: 16
    far: 40.0
    bce_voxels: 1024
    sphere_unet: false  # +50 % CPU step time for no measured gain here (docs/DESIGN_NOTES.md, NeRF branch)
train:
  epochs: 40
  batch_size: 2
  lr: 1.0e-3
  backbone_lr_mult: 1.0
  warmup_steps: 30
  log_every: 5
  threads: 2
runtime:
  proposal_chunk: 32768
