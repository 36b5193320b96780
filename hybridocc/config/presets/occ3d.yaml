# HybridOcc on Occ3D-nuScenes (paper Table III): R50, 256x704 input, probabilistic ray sampling,
# camera-mask mIoU; images as FB-Occ: scaled to width 704 keeping the aspect (900x1600 -> 396x704), bottom
# 256 rows kept; training loss only inside mask_camera (FB-Occ ignore_nonvisible, data.train_mask_camera);
# ImageNet-style R50 (pytorch style, no DCN, no GridMask, as FB-Occ).
# Model classes: 0 free, 1..16 as nuScenes, 17 "others" (mapped at the dataset boundary).
data:
  dataset: occ3d
  train_info: occ3d_infos_train.pkl
  val_info: occ3d_infos_val.pkl
  image_hw: [256, 704]
  image_resize: width_crop
  grid_mask: false
  mean: [123.675, 116.28, 103.53]
  std: [58.395, 57.12, 57.375]
  to_rgb: true
  num_classes: 18
  depth_max: 50.0
  grid:
    lo: [-40.0, -40.0, -1.0]
    hi: [40.0, 40.0, 5.4]
model:
  backbone:
    name: resnet50
    style: pytorch
    dcn_stages: [false, false, false, false]
  nerf:
    sampler: probabilistic
    far: 58.0  # reaches the grid's farthest corner, 56.8 m (checked at build)
eval:
  metric: occ3d
