"""Learning-rate schedule: linear warm-up from lr * warmup_ratio, then cosine to lr * min_lr_ratio."""

from __future__ import annotations

import math


def lr_factor(step: int, total_steps: int, warmup_steps: int, warmup_ratio: float, min_lr_ratio: float) -> float:
    """Multiplier of the base lr at optimizer step ``step`` (0-based)."""
    if warmup_steps > 0 and step < warmup_steps:
        return warmup_ratio + (1.0 - warmup_ratio) * step / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
