"""Image backbone (timm, ``features_only``) + FPN neck, and local pretrained-weight loading.

Feature maps leave the backbone fine -> coarse (as timm returns them) and leave the FPN COARSEST FIRST
(X1 coarsest ... X_L finest, the HybridOcc paper's indexing).
"""

from hybridocc.model.backbone.backbone import TIMM_PRETRAINED, BackboneFPN, ImageBackbone, encoder_max_stride
from hybridocc.model.backbone.checkpoint import (
    CheckpointError,
    LoadReport,
    load_encoder_pretrained,
    load_pretrained,
    read_state_dict,
)
from hybridocc.model.backbone.dcn import ModulatedDeformConv2d
from hybridocc.model.backbone.fpn import FPN

__all__ = [
    "BackboneFPN",
    "CheckpointError",
    "FPN",
    "ImageBackbone",
    "LoadReport",
    "ModulatedDeformConv2d",
    "TIMM_PRETRAINED",
    "encoder_max_stride",
    "load_encoder_pretrained",
    "load_pretrained",
    "read_state_dict",
]
