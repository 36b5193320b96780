# HybridOcc on Occ3D-nuScenes (paper Table III): R50, 256x704 input, probabilistic ray sampling,
# camera-mask mIoU. Model classes: 0 free, 1..16 as nuScenes, 17 "others" (mapped at the dataset boundary).
data:
  dataset: occ3d
  train_info: occ3d_infos_train.pkl
  val_info: occ3d_infos_val.pkl
  image_hw: [256, 704]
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
  nerf:
    sampler: probabilistic
    far: 50.0
eval:
  metric: occ3d
