import pytest
import torch

from codec.losses import masked_rate_loss, multi_camera_tilted_rate, tilted_rate_loss


def _bits(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(2, 4, 3, 3, generator=g) * 8


def test_alpha_one_is_the_masked_rate():
    b = _bits()
    m = (torch.rand_like(b) > 0.5).float()
    assert torch.allclose(tilted_rate_loss(b, m, alpha=1.0), masked_rate_loss(b, m))


def test_full_mask_gives_the_plain_rate_for_any_alpha():
    b = _bits(1)
    ones = torch.ones_like(b)
    for alpha in (0.0, 0.4, 1.0):
        assert torch.allclose(tilted_rate_loss(b, ones, alpha), b.flatten(1).mean(1), rtol=1e-5)


def test_tilting_reduces_the_reward_for_dropping_expensive_entries():
    """Dropping the single most expensive entry saves less loss when alpha < 1 (eq. 5)."""
    b = torch.tensor([[1.0, 1.0, 1.0, 9.0]])
    drop_max = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    full = torch.ones_like(b)
    saving = {a: (tilted_rate_loss(b, full, a) - tilted_rate_loss(b, drop_max, a)).item()
              for a in (1.0, 0.4)}
    assert saving[0.4] < saving[1.0]


def test_multi_camera_sums_per_camera_losses_and_has_gradients():
    bits = [_bits(2), _bits(3)]
    logits = [torch.zeros_like(b, requires_grad=True) for b in bits]
    masks = [torch.sigmoid(lg) for lg in logits]
    total = multi_camera_tilted_rate(bits, masks, alpha=0.4)
    expected = tilted_rate_loss(bits[0], masks[0]) + tilted_rate_loss(bits[1], masks[1])
    assert torch.allclose(total, expected)
    total.sum().backward()
    assert all(lg.grad is not None and lg.grad.abs().sum() > 0 for lg in logits)


def test_bad_alpha_is_refused():
    with pytest.raises(ValueError):
        tilted_rate_loss(_bits(), torch.ones(2, 4, 3, 3), alpha=1.5)
