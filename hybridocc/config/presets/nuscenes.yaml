# HybridOcc on SurroundOcc-nuScenes, paper §IV-C. The schema defaults ARE this setting
# (R101 from FCOS3D, 900x1600 padded to 928x1600, FPN 256 x 4 levels, SCA layers 6/3/1/3,
# points 8/4/4/4, SceneRF ResnetFC field, occupancy-aware sampling 128 -> 32, θ = 0.5, 24 epochs).
