# The SurroundOcc baseline (anchors.md §1.5-1.10) built from hybridocc's parts: dense queries at
# 25x25x2 / 50x50x4 / 100x100x8 (dims 512/256/128, layers 6/3/1, points 8/4/2), per-layer 3D convs,
# 3D-deconv decoder to 200x200x16, four heads, CE + geo/sem scal losses.
model:
  arch: surroundocc
  backbone:
    fpn_channels: 512
    num_levels: 3
  nerf:
    enabled: false
loss:
  scal: true
