"""multiscale_labels vs a slow loop reference, hand-made block rules, level_weights."""

from __future__ import annotations

from collections import Counter

import pytest
import torch

from hybridocc.losses import level_weights, multiscale_labels


def _loop_reference(v: torch.Tensor, f: int, ignore: int = 255) -> torch.Tensor:
    b, x, y, z = v.shape
    out = torch.empty(b, x // f, y // f, z // f, dtype=torch.long)
    for bi in range(b):
        for i in range(x // f):
            for j in range(y // f):
                for k in range(z // f):
                    kids = v[bi, i * f:(i + 1) * f, j * f:(j + 1) * f, k * f:(k + 1) * f].flatten().tolist()
                    votes = Counter(c for c in kids if c not in (0, ignore))
                    if votes:
                        best = max(votes.values())
                        out[bi, i, j, k] = min(c for c, n in votes.items() if n == best)
                    elif 0 in kids:
                        out[bi, i, j, k] = 0
                    else:
                        out[bi, i, j, k] = ignore
    return out


@pytest.mark.parametrize("factor", [2, 4])
def test_matches_loop_reference(factor):
    g = torch.Generator().manual_seed(factor)
    v = torch.randint(0, 5, (2, 8, 8, 4), generator=g)  # few classes: many ties
    v[torch.rand(v.shape, generator=g) < 0.5] = 0
    v[torch.rand(v.shape, generator=g) < 0.3] = 255
    v[0, :factor, :factor, :factor] = 255  # one all-ignore block
    got = multiscale_labels(v, factor)
    assert got.shape == (2, 8 // factor, 8 // factor, 4 // factor) and got.dtype == torch.int64
    assert torch.equal(got, _loop_reference(v, factor))
    assert got[0, 0, 0, 0] == 255


def test_block_rules_by_hand():
    def block(children):
        return torch.tensor(children).reshape(1, 2, 2, 2)

    assert multiscale_labels(block([0, 0, 0, 0, 0, 0, 0, 3]), 2).item() == 3          # any semantic wins
    assert multiscale_labels(block([4, 4, 2, 2, 0, 0, 0, 255]), 2).item() == 2        # tie -> smaller id
    assert multiscale_labels(block([4, 4, 4, 2, 2, 255, 255, 255]), 2).item() == 4    # majority
    assert multiscale_labels(block([0] + [255] * 7), 2).item() == 0                   # empty + ignore -> 0
    assert multiscale_labels(block([255] * 8), 2).item() == 255                       # all ignore
    assert multiscale_labels(block([0] * 8), 2).item() == 0                           # all empty
    v = block([0, 1, 2, 3, 0, 0, 0, 0]).to(torch.uint8)
    assert torch.equal(multiscale_labels(v, 1), v.long())


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="divide"):
        multiscale_labels(torch.zeros(1, 6, 4, 4, dtype=torch.long), 4)
    with pytest.raises(ValueError, match="num_classes"):
        multiscale_labels(torch.full((1, 2, 2, 2), 7), 2, num_classes=5)
    with pytest.raises(ValueError, match="B, X, Y, Z"):
        multiscale_labels(torch.zeros(4, 4, 4, dtype=torch.long), 2)


def test_level_weights():
    assert level_weights() == [0.125, 0.25, 0.5, 1.0]
    assert level_weights(3, decay=0.1) == pytest.approx([0.01, 0.1, 1.0])


def test_label_pyramid_is_multiscale_labels_per_level():
    from hybridocc.losses import label_pyramid

    g = torch.Generator().manual_seed(0)
    vox = torch.randint(0, 5, (2, 16, 8, 8), generator=g)
    vox[0, :2, :2, :2] = 255
    pyr = label_pyramid(vox, 4)
    assert [tuple(t.shape) for t in pyr] == [(2, 2, 1, 1), (2, 4, 2, 2), (2, 8, 4, 4), (2, 16, 8, 8)]
    for l, t in enumerate(pyr):
        assert torch.equal(t, multiscale_labels(vox, 2 ** (3 - l)))
    with pytest.raises(ValueError, match="num_levels"):
        label_pyramid(vox, 0)
