"""The temporal prior's training: its cache holds the symbols the stream codes, a run
resumes exactly, training lowers the held-out rate, shipping composes zoo models."""

import numpy as np
import pytest
import torch
from test_sparc_train import setup  # noqa: F401 (the module fixture: demos + a backbone)

from codec import temporal_train as tt
from codec.learned import SparcDecoder, SparcEncoder
from codec.train import ship_sparc_from_backbone
from codec.zoo import load
from sparc_stream.dataset import iter_demos
from sparc_stream.types import CAMERAS


@pytest.fixture(scope="module")
def caches(setup):  # noqa: F811
    tmp, paths, backbone, _ = setup
    point = tmp / "sparc_init.safetensors"
    ship_sparc_from_backbone(str(backbone), str(point))
    base, points = load(str(backbone)), {"p": load(str(point))}
    train = tt.cached(base, points, [str(paths["train"])], 2, 4, tmp / "cache")
    val = tt.cached(base, points, [str(paths["val"])], 2, 4, tmp / "cache")
    return tmp, paths, base, train, val


def _trainer(caches, out, **kw):
    tmp, paths, base, train, val = caches
    cfg = tt.TemporalTrainConfig(data=[str(paths["train"])], val_data=[str(paths["val"])],
                                 masks_from=["p"], out=str(tmp / out), batch=4, val_rows=8,
                                 spacing=4, checkpoint_every=5, width=16, lr=1e-2, **kw)
    return tt.TemporalTrainer(cfg, base, train, val)


def test_the_cache_holds_the_symbols_the_stream_codes(caches):
    tmp, paths, base, _, val = caches
    demo = next(iter_demos(paths["val"], cameras=CAMERAS))
    for row, step in ((0, 0), (3, 6)):
        for k, cam in enumerate(CAMERAS):
            enc = SparcEncoder(base, camera=k)
            frame = enc.encode(demo.images[cam][step])
            dec = SparcDecoder(base, camera=k)
            dec.decode(frame)
            assert np.array_equal(dec.last_symbols, val.y[row, k].numpy())
            x = torch.from_numpy(demo.images[cam][step]).permute(2, 0, 1)[None].float() / 255
            _, z = base.model.analyze(x)
            eb = base.model.backbone.entropy_bottleneck
            assert np.array_equal(eb.symbols(z)[0], val.z[row, k].numpy())
    # Spacing 4 at stride 2: two rows back within a demo of 10 rows, none for the first two.
    assert list(val.partner[:4]) == [-1, -1, 0, 1] and list(val.partner[10:13]) == [-1, -1, 10]
    assert val.masks["p"].all()  # an untrained selector keeps every entry


def test_training_lowers_the_rate_and_resumes_exactly(caches):
    straight = _trainer(caches, "t_a", steps=10)
    straight.run()
    before, after = straight.history[0]["val"], straight.history[-1]["val"]
    for source in ("unmasked", "p"):
        assert after[source]["bpp_total"] < before[source]["bpp_total"]
        # The backbone's own rate of the same symbols does not move with training.
        assert after[source]["base_bpp_total"] == pytest.approx(before[source]["base_bpp_total"])
    half = _trainer(caches, "t_b", steps=10)
    half.run(until=5)
    resumed = _trainer(caches, "t_b", steps=10, resume=True)
    assert resumed.step == 5
    resumed.run()
    for (name, a), b in zip(straight.prior.state_dict().items(),
                            resumed.prior.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)


def test_options_are_checked():
    from sparc_stream.config import ConfigError

    with pytest.raises(ConfigError, match="multiple"):
        tt.TemporalTrainConfig(data=["x"], spacing=5, stride=2).validate()
    with pytest.raises(ConfigError, match="masks-from"):
        tt.TemporalTrainConfig(data=["x"], masks_from=[], unmasked_share=0.5).validate()
