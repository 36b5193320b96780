"""Density fields f(feature, gamma(x)) -> sigma >= 0 (paper §III-C eq. 3, class-agnostic).

Density link: sigma = softplus(raw - density_shift) with density_shift = 1 (SceneRF, anchors §3.5).
softplus keeps sigma >= 0 with a non-vanishing gradient for negative raw values (unlike relu), and
the shift starts a freshly initialised field at sigma ~ softplus(-1) = 0.31 per metre: semi-transparent,
so the first renders spread their weight over the ray instead of stopping at the first sample.
Both fields use the same link (Instant-NGP's exp link is not used: it overflows easily in fp16/bf16).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


NO_GRAD_BLOCK_ROWS = 4096
"""Rows per block of :meth:`ResnetMLP._forward_no_grad` (4096 x width 512 float32 = 8 MiB per temporary)."""


def _kaiming(layer: nn.Linear) -> nn.Linear:
    nn.init.kaiming_normal_(layer.weight, a=0.0, mode="fan_in")
    nn.init.zeros_(layer.bias)
    return layer


def _check_inputs(features: Tensor, encoded: Tensor, feat_dim: int, in_dim: int, where: str) -> None:
    if features.shape[-1] != feat_dim or encoded.shape[-1] != in_dim or features.shape[:-1] != encoded.shape[:-1]:
        raise ValueError(
            f"{where}: expected features (..., {feat_dim}) and encoded (..., {in_dim}) with equal leading dims, "
            f"got {tuple(features.shape)} and {tuple(encoded.shape)}"
        )


class ResnetBlock(nn.Module):
    """x + fc1(relu(fc0(relu(x)))), fc1 zero-initialised (the block starts as the identity)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.fc0 = _kaiming(nn.Linear(width, width))
        self.fc1 = nn.Linear(width, width)
        nn.init.zeros_(self.fc1.weight)
        nn.init.zeros_(self.fc1.bias)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.fc1(F.relu(self.fc0(F.relu(x))))


class ResnetMLP(nn.Module):
    """SceneRF / pixelNeRF ResnetFC (anchors §3.5), raw outputs.

    x = Linear(in_dim, width)(encoded); before block b: x = x + Linear_b(features); after the blocks
    out = Linear(width, out_dim)(relu(x)). features (..., feat_dim), encoded (..., in_dim) -> (..., out_dim).
    """

    def __init__(self, feat_dim: int, in_dim: int, width: int = 512, num_blocks: int = 3, out_dim: int = 1) -> None:
        super().__init__()
        if min(feat_dim, in_dim, width, num_blocks, out_dim) < 1:
            raise ValueError(f"ResnetMLP: all sizes must be >= 1, got {feat_dim}, {in_dim}, {width}, {num_blocks}, {out_dim}")
        self.feat_dim, self.in_dim = int(feat_dim), int(in_dim)
        self.lin_in = _kaiming(nn.Linear(in_dim, width))
        self.lin_feat = nn.ModuleList(_kaiming(nn.Linear(feat_dim, width)) for _ in range(num_blocks))
        self.blocks = nn.ModuleList(ResnetBlock(width) for _ in range(num_blocks))
        self.lin_out = _kaiming(nn.Linear(width, out_dim))

    def forward(self, features: Tensor, encoded: Tensor) -> Tensor:
        _check_inputs(features, encoded, self.feat_dim, self.in_dim, type(self).__name__)
        if not torch.is_grad_enabled() and features.numel():
            return self._forward_no_grad(features, encoded)
        x = self.lin_in(encoded)
        for lin_feat, block in zip(self.lin_feat, self.blocks):
            x = block(x + lin_feat(features))
        return self.lin_out(F.relu(x))

    def _forward_no_grad(self, features: Tensor, encoded: Tensor) -> Tensor:
        """The same function without autograd (the proposals' field evaluations): the residual
        stream is updated in place (``addmm_``; the input, fc0 and output biases go into their GEMMs, the
        feature and fc1 biases are added in place), the ReLUs are in place, and
        the points go through in row blocks of :data:`NO_GRAD_BLOCK_ROWS`, so that a block's (rows, width)
        temporaries stay in cache instead of streaming (P, width) tensors through memory between GEMMs.
        Under CPU / CUDA autocast it computes in the autocast dtype (weights cast once per call), as the
        autograd path's autocast linears do. Equal to :meth:`forward` with grad to float rounding (tested)."""
        lead = features.shape[:-1]
        f2, e2 = features.reshape(-1, self.feat_dim), encoded.reshape(-1, self.in_dim)  # (..., F) -> (P, F)
        dtype = f2.dtype
        if torch.is_autocast_enabled(f2.device.type):
            dtype = torch.get_autocast_dtype(f2.device.type)
        elif f2.dtype != e2.dtype:
            raise ValueError(f"ResnetMLP: features and encoded must share a dtype, got {f2.dtype} and {e2.dtype}")

        def wt(layer: nn.Linear) -> tuple[Tensor, Tensor]:  # (out, in) -> (in, out) transposed view, bias
            return layer.weight.to(dtype).t(), layer.bias.to(dtype)

        w_in, w_feat = wt(self.lin_in), [wt(lf) for lf in self.lin_feat]
        w_blocks = [(wt(b.fc0), wt(b.fc1)) for b in self.blocks]
        w_out = wt(self.lin_out)
        out = f2.new_empty(f2.shape[0], w_out[0].shape[1], dtype=dtype)
        with torch.autocast(f2.device.type, enabled=False):
            for s in range(0, f2.shape[0], NO_GRAD_BLOCK_ROWS):
                f, e = f2[s:s + NO_GRAD_BLOCK_ROWS].to(dtype), e2[s:s + NO_GRAD_BLOCK_ROWS].to(dtype)
                x = torch.addmm(w_in[1], e, w_in[0])  # (r, width)
                for (wf, bf), ((w0, b0), (w1, b1)) in zip(w_feat, w_blocks):
                    x.addmm_(f, wf).add_(bf)  # x + lin_feat(features)
                    h = torch.addmm(b0, torch.relu(x), w0).relu_()  # relu(fc0(relu(x)))
                    x.addmm_(h, w1).add_(b1)  # x + fc1(h)
                torch.addmm(w_out[1], x.relu_(), w_out[0], out=out[s:s + NO_GRAD_BLOCK_ROWS])
        return out.reshape(*lead, out.shape[1])


class TinyMLP(nn.Module):
    """Instant-NGP-style light MLP on concat [feature, encoded]: ``num_hidden`` ReLU layers of ``width``.
    features (..., feat_dim), encoded (..., in_dim) -> (..., out_dim)."""

    def __init__(self, feat_dim: int, in_dim: int, width: int = 64, num_hidden: int = 2, out_dim: int = 1,
                 zero_out: bool = False) -> None:
        super().__init__()
        if min(feat_dim, in_dim, width, num_hidden, out_dim) < 1:
            raise ValueError(f"TinyMLP: all sizes must be >= 1, got {feat_dim}, {in_dim}, {width}, {num_hidden}, {out_dim}")
        self.feat_dim, self.in_dim = int(feat_dim), int(in_dim)
        layers: list[nn.Module] = []
        d = feat_dim + in_dim
        for _ in range(num_hidden):
            layers += [_kaiming(nn.Linear(d, width)), nn.ReLU()]
            d = width
        out = _kaiming(nn.Linear(d, out_dim))
        if zero_out:
            nn.init.zeros_(out.weight)
        layers.append(out)
        self.net = nn.Sequential(*layers)

    def forward(self, features: Tensor, encoded: Tensor) -> Tensor:
        _check_inputs(features, encoded, self.feat_dim, self.in_dim, type(self).__name__)
        return self.net(torch.cat([features, encoded], dim=-1))


class _DensityField(nn.Module):
    density_shift: float

    def output_layer(self) -> nn.Linear:
        """The last linear layer (the raw density)."""
        return self.mlp.lin_out if isinstance(self.mlp, ResnetMLP) else self.mlp.net[-1]

    @torch.no_grad()
    def scale_output_(self, factor: float) -> "_DensityField":
        """Multiply the output layer's weights by ``factor`` (in place; the bias stays): factor << 1 starts the
        field near its constant density softplus(bias - density_shift), with a small gradient into its inputs."""
        self.output_layer().weight.mul_(float(factor))
        return self

    def raw(self, features: Tensor, encoded: Tensor) -> Tensor:
        return self.mlp(features, encoded)[..., 0]

    def forward(self, features: Tensor, encoded: Tensor) -> Tensor:
        """features (..., F), encoded (..., E) -> sigma (...) >= 0."""
        return F.softplus(self.raw(features, encoded) - self.density_shift)


class ResnetField(_DensityField):
    """SceneRF density field: ResnetMLP with one output, sigma = softplus(raw - density_shift)."""

    def __init__(self, feat_dim: int, in_dim: int, width: int = 512, num_blocks: int = 3, density_shift: float = 1.0) -> None:
        super().__init__()
        self.mlp = ResnetMLP(feat_dim, in_dim, width, num_blocks, out_dim=1)
        self.density_shift = float(density_shift)


class TinyField(_DensityField):
    """Light density field: TinyMLP with one output, sigma = softplus(raw - density_shift)."""

    def __init__(self, feat_dim: int, in_dim: int, width: int = 64, num_hidden: int = 2, density_shift: float = 1.0) -> None:
        super().__init__()
        self.mlp = TinyMLP(feat_dim, in_dim, width, num_hidden, out_dim=1)
        self.density_shift = float(density_shift)


class GaussianHead(nn.Module):
    """Probabilistic-sampler head: point feature + PE at a Gaussian's initial mean -> (Δμ, Δσ) (..., 2).
    The output layer is zero-initialised, so training starts from the evenly spaced means and base std."""

    def __init__(self, feat_dim: int, in_dim: int, width: int = 64, num_hidden: int = 2) -> None:
        super().__init__()
        self.mlp = TinyMLP(feat_dim, in_dim, width, num_hidden, out_dim=2, zero_out=True)

    def forward(self, features: Tensor, encoded: Tensor) -> Tensor:
        return self.mlp(features, encoded)
