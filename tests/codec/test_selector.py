import pytest
import torch

from codec.models import count_parameters
from codec.selector import TemporalMaskSelector, hard_mask
from codec.sparc import SPARC, SparcConfig


def _selector(**kw):
    torch.manual_seed(0)
    return TemporalMaskSelector(u_channels=48, latent_channels=32, state_dim=9, **kw)


def test_paper_widths_give_about_three_million_parameters():
    # Appendix Table: latent channels 320, 2 layers, 8 heads, MLP hidden 1280 -> ~3 M.
    sel = TemporalMaskSelector(u_channels=480, latent_channels=320)
    assert 2.5e6 < count_parameters(sel) < 3.5e6
    assert sel.blocks[0].mlp[0].out_features == 1280 and len(sel.blocks) == 2
    assert sel.blocks[0].attn.num_heads == 8


def test_logits_have_the_latent_shape_for_any_size():
    sel = _selector()
    for h, w in ((8, 8), (16, 12)):
        logits = sel(torch.randn(2, 2, 48, h, w), torch.randn(2, 9), torch.tensor([0, 2]))
        assert logits.shape == (2, 32, h, w)


def test_state_camera_and_memory_all_change_the_logits():
    sel = _selector()
    for block in sel.blocks:  # FiLM starts at identity; give it weights to see its effect
        torch.nn.init.normal_(block.film.weight, std=0.1)
    H, s, c = torch.randn(1, 2, 48, 4, 4), torch.randn(1, 9), torch.tensor([0])
    base = sel(H, s, c)
    assert not torch.allclose(base, sel(H, s + 1, c))
    assert not torch.allclose(base, sel(H, s, torch.tensor([1])))
    H2 = H.clone()
    H2[:, 0] += 1  # only the past feature differs
    assert not torch.allclose(base, sel(H2, s, c))


def test_wrong_memory_length_is_refused():
    with pytest.raises(ValueError, match="memory slots"):
        _selector()(torch.randn(1, 3, 48, 4, 4), torch.randn(1, 9), torch.tensor([0]))


def test_gumbel_mask_is_binary_with_gradients():
    sel = _selector()
    logits = torch.zeros(2, 32, 4, 4, requires_grad=True)
    m = sel.gumbel_mask(logits)
    values = m.detach()
    assert torch.all((values - values.round()).abs() < 1e-6)
    (m * torch.arange(m.numel()).view_as(m)).sum().backward()
    assert logits.grad.abs().sum() > 0


def test_hard_mask_ratio_and_threshold():
    logits = torch.randn(1, 32, 4, 4)
    for ratio in (0.0, 0.5, 0.9, 1.0):
        m = hard_mask(logits, ratio)
        assert m.sum().item() == 512 - round(ratio * 512)
        if 0 < ratio < 1:  # the kept entries are the largest logits
            assert logits[m.bool()].min() >= logits[~m.bool()].max()
    assert torch.equal(hard_mask(logits), (logits > 0).float())


def test_sparc_training_pass_masks_y_and_trains_the_selector():
    torch.manual_seed(0)
    model = SPARC(SparcConfig(N=16, M=24)).train()
    x = torch.rand(2, 3, 64, 64)
    out = model(x, state=torch.randn(2, 9), camera=torch.tensor([0, 1]))
    assert out["m"].shape == out["y_hat"].shape == out["b"].shape
    (out["x_hat"].mean() + (out["m"] * out["b"]).mean()).backward()
    assert model.selector.head.weight.grad.abs().sum() > 0
