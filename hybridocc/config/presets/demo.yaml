# What `make demo` trains (python -m hybridocc.demo): preset `synthetic` + the recipe below, the regime where
# the model learns geometry above the ground in a CPU budget (docs/performance.md). `make tables` trains every
# row in this recipe too (hybridocc.engine.ablate: the model, loss and lr entries; the tables set their own
# budget and cadence). Measurements of each model change: docs/DESIGN_NOTES.md and docs/performance.md.
base: synthetic
model:
  backbone:
    # timm's ResNet-10-T (deep 3-conv stem, one BasicBlock per stage, the same 64 / 128 / 256 / 512 channels
    # into the FPN), trained from scratch like synthetic's ResNet-18: its forward + backward over the 6 images
    # costs about half ResNet-18's; on paired seeds the same SC IoU within 0.3 and a higher mIoU
    name: resnet10t
    # the paper's encoder layout: three backbone levels, the FPN's stride-2 conv makes the fourth (coarsest);
    # the last stage (512 channels on 3 x 5 maps, the least efficient conv backward of the step) is not built
    out_indices: [1, 2, 3]
    # torchvision's 7x7/2 stem conv (3 -> 64) in place of ResNet-10-T's three 3x3 convs, whose 32 -> 64 conv
    # is the most expensive conv of a step and needs its input's gradient: encoder forward + backward about a
    # quarter cheaper, the same quality on paired seeds
    stem: plain
  transformer:
    # two encoder layers (SCA + FFN + sparse conv) at V3 and V4, not one: more spatial context for the fine
    # classifiers, which call most of the occupied voxels above the ground empty (docs/performance.md)
    num_layers: [2, 1, 2, 2]
    # one submanifold conv (not two) per sparse conv block at the finest level V4, the largest sparse cost of
    # the step (~9k queries): a step ~6 % shorter, SC IoU higher on 3 of 3 paired seeds, mIoU equal
    conv_depth: [2, 2, 2, 1]
    # every query also samples the images where its column meets the ground (the synthetic rig's ground lies
    # at -1.84 m in the LiDAR frame): a cue to its depth along the camera ray, which the voxel centre alone
    # does not give (docs/performance.md, "Column anchors")
    column_anchors: [-1.8]
    # a LiDAR-supervised depth distribution per pixel, whose evidence about each voxel (the surface seen at its
    # centre lies in front of it, inside it) every query embeds: the depth along the camera ray that image
    # features alone do not give (docs/performance.md, "The depth cue")
    depth_cue: true
  nerf:
    # a step ~5 % shorter than with synthetic's 96, SC IoU / mIoU equal within the spread of 3 paired seeds
    rays_per_camera: 64
loss:
  # SurroundOcc's geo / sem scene-class-affinity terms on every level's CE: with CE alone the model learns
  # the ground and little above it in this budget (SC IoU = the per-voxel prior's); with scal it finds the
  # objects too
  scal: true
  # with empty_weight 1 the model predicts a third to a half of the voxels above the ground at every level;
  # half the CE weight of "empty" (and lr 2e-3) raises the above-ground SC IoU (docs/performance.md)
  empty_weight: 0.5
train:
  max_steps: 1080  # the budget: the validation metrics flatten after it (docs/performance.md)
  lr: 2.0e-3  # with loss.empty_weight 0.5 (docs/performance.md)
  val_every: 270  # validation at 25 / 50 / 75 % of the budget (and the final one): the report's curve
  ckpt_every: 60  # a killed demo loses at most 60 steps (a rerun resumes from the newest checkpoint)
