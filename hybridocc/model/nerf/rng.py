"""Random draws of the NeRF branch, from an optional ``torch.Generator`` (seeded tests) or the global RNG."""

from __future__ import annotations

import torch
from torch import Tensor


def uniform(shape: tuple[int, ...], generator: torch.Generator | None, device, dtype=torch.float32) -> Tensor:
    """U[0, 1) of ``shape`` on ``device``, drawn from ``generator`` (on its own device) when given."""
    if generator is None:
        return torch.rand(shape, device=device, dtype=dtype)
    return torch.rand(shape, generator=generator, device=generator.device, dtype=dtype).to(device)


def normal(shape: tuple[int, ...], generator: torch.Generator | None, device, dtype=torch.float32) -> Tensor:
    """N(0, 1) of ``shape`` on ``device``, drawn from ``generator`` (on its own device) when given."""
    if generator is None:
        return torch.randn(shape, device=device, dtype=dtype)
    return torch.randn(shape, generator=generator, device=generator.device, dtype=dtype).to(device)
