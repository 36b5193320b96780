"""Pure-PyTorch kernels, each with a slow reference: deformable attention, sparse conv, scatter."""

from hybridocc.ops import debug
from hybridocc.ops.ms_deform_attn import (
    default_chunk_size,
    deform_attn_init_,
    level_shapes,
    ms_deform_attn,
    ms_deform_attn_reference,
)
from hybridocc.ops.scatter import scatter_count, scatter_mean, scatter_sum
from hybridocc.ops.sparse_conv import (
    SparseVoxels,
    SubMConv3d,
    SubMRulebook,
    build_subm_rulebook,
    sparse_conv_backend_available,
    spconv_importable,
)

__all__ = [
    "debug", "default_chunk_size", "deform_attn_init_", "level_shapes", "ms_deform_attn", "ms_deform_attn_reference",
    "SparseVoxels", "SubMConv3d", "SubMRulebook", "build_subm_rulebook", "sparse_conv_backend_available",
    "spconv_importable", "scatter_count", "scatter_mean", "scatter_sum",
]
