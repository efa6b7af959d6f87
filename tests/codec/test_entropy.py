import numpy as np
import pytest
import torch

from codec.api import CorruptPayload
from codec.entropy import EntropyBottleneck, GaussianConditional, TablesNotBuilt


def test_coding_refuses_before_update():
    eb = EntropyBottleneck(4)
    with pytest.raises(TablesNotBuilt):
        eb.compress(torch.zeros(1, 4, 2, 2))
    gc = GaussianConditional()
    with pytest.raises(TablesNotBuilt):
        gc.compress(np.zeros(3, np.int64), np.zeros(3, np.int16))


def test_factorized_pmf_is_a_distribution_and_matches_likelihoods():
    torch.manual_seed(0)
    eb = EntropyBottleneck(8).eval()
    eb.update()
    assert np.allclose(eb._tables.sum(1), 1.0, atol=5e-3)
    z = torch.randn(1, 8, 3, 3) * 2
    _, lik = eb(z)
    s = eb.symbols(z)[0]
    table = eb._tables[np.arange(8)[:, None, None], s + eb.tail]
    assert np.allclose(lik[0].detach().numpy(), table, rtol=1e-4)


def test_gaussian_bytes_match_estimated_bits():
    """Realistic latent size (256x256 image, M=192): coded bytes within 2 % of -log2 p."""
    rng = np.random.default_rng(1)
    gc = GaussianConditional()
    gc.update()
    n = 16 * 16 * 192
    scales = torch.from_numpy(np.exp(rng.uniform(np.log(0.2), np.log(8.0), n)))
    means = torch.from_numpy(rng.normal(0, 2, n))
    y = means + scales * torch.from_numpy(rng.normal(size=n))
    idx = gc.build_indexes(scales)
    stds = gc.scale_table.numpy()[idx.astype(int)]
    sym = gc.symbols(y, means)
    lik = gc.likelihood(torch.from_numpy(sym.astype(float)), torch.from_numpy(stds),
                        torch.zeros(n, dtype=torch.float64))
    est_bits = -torch.log2(lik).sum().item()
    data = gc.compress(sym, idx)
    assert len(data) * 8 <= est_bits * 1.02 + 64
    assert len(data) * 8 >= est_bits * 0.98
    assert np.array_equal(gc.decompress(data, idx), sym)


def test_fewer_symbols_fewer_bytes():
    gc = GaussianConditional()
    gc.update()
    rng = np.random.default_rng(2)
    sym = rng.integers(-4, 5, 10000)
    idx = np.full(10000, 30, np.int16)
    assert len(gc.compress(sym[:5000], idx[:5000])) < 0.6 * len(gc.compress(sym, idx))


def test_partial_word_bitstream_is_refused():
    # ANS cannot tell every truncation from valid data; the payload CRC (tested on the
    # stream) catches the rest. A torn 32-bit word is always refused here.
    gc = GaussianConditional()
    gc.update()
    sym = np.random.default_rng(3).integers(-4, 5, 2000)
    idx = np.full(2000, 30, np.int16)
    data = gc.compress(sym, idx)
    with pytest.raises(CorruptPayload):
        gc.decompress(data[:-1], idx)


def test_lower_bound_gradient_only_pushes_clamped_values_up():
    from codec.entropy import _lower_bound

    x = torch.tensor([-1.0, -1.0, 2.0], requires_grad=True)
    y = _lower_bound(x, 0.11)
    assert torch.allclose(y, torch.tensor([0.11, 0.11, 2.0]))
    # d(loss)/dy = [+1, -1, +1]: descent lowers x[0] (blocked), raises x[1] (passes).
    (y * torch.tensor([1.0, -1.0, 1.0])).sum().backward()
    assert x.grad.tolist() == [0.0, -1.0, 1.0]


def test_words_the_ans_coder_refuses_when_built_are_corrupt_payloads():
    """Found by the fuzzer: a bitstream whose last word is 0 fails in the coder's
    constructor, before decoding; it must still be a typed CorruptPayload."""
    eb = EntropyBottleneck(4)
    eb.update()
    with pytest.raises(CorruptPayload):
        eb.decompress(b"\x00\x00\x00\x00", (1, 4, 1, 1))
    gc = GaussianConditional()
    gc.update()
    with pytest.raises(CorruptPayload):
        gc.decompress(b"\x01\x00\x00\x00\x00\x00\x00\x00", np.zeros(3, np.int16))
