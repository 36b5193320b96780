# HybridOcc on SurroundOcc-nuScenes, paper §IV-C. The schema defaults ARE this setting
# (R101-DCN from FCOS3D: caffe style, DCNv2 in stages 3-4; GridMask p 0.7; 900x1600 padded to 960x1600
# = a multiple of the FPN's stride 64, FPN 256 x 4 levels, SCA layers 6/3/1/3,
# points 8/4/4/4, SceneRF ResnetFC field, occupancy-aware sampling 128 -> 32, θ = 0.5, 24 epochs).
