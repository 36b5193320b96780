# HybridOcc on SemanticKITTI (paper Table II): monocular cam2 cropped to 370x1220, EfficientNet-B7,
# 256x256x32 grid at 0.2 m in the velodyne frame, 20 classes, 30 epochs.
data:
  dataset: semantickitti
  train_info: ""
  val_info: ""
  cameras: [CAM2]
  mean: [123.675, 116.28, 103.53]
  std: [58.395, 57.12, 57.375]
  to_rgb: true
  photometric_aug: false
  grid_mask: false
  num_classes: 20
  depth_max: 51.2
  grid:
    lo: [0.0, -25.6, -2.0]
    hi: [51.2, 25.6, 4.4]
    shape: [256, 256, 32]
model:
  backbone:
    name: efficientnet_b7
    frozen_stages: -1
    style: pytorch
    dcn_stages: [false, false, false, false]
  nerf:
    far: 58.0  # reaches the grid's farthest corner, 57.4 m (checked at build)
loss:
  class_weights: semantickitti  # 1/ln(f + 0.001), MonoScene's frequencies (anchors §5.4)
train:
  epochs: 30
