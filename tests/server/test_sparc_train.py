"""SPARC's warm-up and joint phases through a tiny frozen policy, on a recorded-layout
file: the latent cache holds the stream's own latents, runs resume bit for bit, and a
trained selector makes `sparc` write fewer bytes than its backbone."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_fixtures import tiny_config

from codec import latent_cache
from codec.learned import SparcDecoder, SparcEncoder
from codec.sparc_train import SparcTrainConfig, SparcTrainer
from codec.train import BackboneTrainConfig, train_backbone
from codec.zoo import load
from codec.zoo import save as save_zoo
from server.policy.checkpoint import save_policy
from server.policy.flow import FlowPolicy
from sparc_stream.config import ConfigError
from sparc_stream.dataset import DemoWriter
from sparc_stream.types import CAMERAS

pytest.importorskip("h5py")
SIZE = 64


def _frames(rng, steps):
    """Smoothly moving coloured squares on a grey table: some structure to code."""
    frames = np.full((steps, SIZE, SIZE, 3), 120, np.uint8)
    for t in range(steps):
        x = 8 + t
        frames[t, 20:36, x:x + 12] = (200, 30, 30)
        frames[t, 40:52, 40:56] = rng.integers(0, 255, 3)
    return frames


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sparc")
    rng = np.random.default_rng(0)
    paths = {}
    for split, n in (("train", 3), ("val", 2)):
        paths[split] = tmp / f"{split}.hdf5"
        with DemoWriter(paths[split], {"env_name": "Lift"}, compression=None) as w:
            for _ in range(n):
                steps = 20
                w.add("lift", "pick up the red cube",
                      {c: _frames(rng, steps) for c in CAMERAS},
                      rng.normal(size=(steps, 9)).astype(np.float32),
                      np.tanh(rng.normal(size=(steps, 7))).astype(np.float32))
    backbone = tmp / "bb.safetensors"
    train_backbone(BackboneTrainConfig(
        data=[str(paths["train"])], out=str(tmp / "bb"), N=8, M=16, steps=4, batch=4,
        frame_stride=1, val_frames=4, lr=1e-3, ship=str(backbone)))
    # Four steps leave the hyper-decoder predicting scales near zero; wide scales make
    # every entry cost bits, as in a trained model, so the rate has something to save.
    bb = load(str(backbone))
    with torch.no_grad():
        bb.model.backbone.h_s_head.bias[bb.model.cfg.M:] += 3.0
    save_zoo(bb.model, backbone, bb.manifest)
    torch.manual_seed(0)
    policy = FlowPolicy(tiny_config(image_size=SIZE, vocab=("<pad>", "<unk>", "cube", "pick",
                                                            "red", "the", "up")))
    policy_path = save_policy(policy, tmp / "policy.safetensors")
    return tmp, paths, backbone, policy_path


def _trainer(setup, stage, out, **kw):
    from server.policy import load_policy

    tmp, paths, backbone, policy_path = setup
    base = load(str(backbone))
    train = latent_cache.cached(base.model, base.weights_hash, [str(paths["train"])], 2,
                                tmp / "cache")
    val = latent_cache.cached(base.model, base.weights_hash, [str(paths["val"])], 2,
                              tmp / "cache")
    cfg = SparcTrainConfig(data=[str(paths["train"])], val_data=[str(paths["val"])],
                           out=str(tmp / out), batch=3, val_rows=6, checkpoint_every=2,
                           lr=1e-3, **kw)
    return SparcTrainer(cfg, stage, base, load_policy(policy_path), train, val)


def test_the_cache_holds_the_latents_the_stream_decodes(setup):
    tmp, paths, backbone, _ = setup
    base = load(str(backbone))
    cache = latent_cache.build(base.model, [str(paths["val"])], stride=2)
    assert len(cache) == 2 * 10 and cache.y_hat.shape[1] == len(CAMERAS)
    # Row 3 of the first demo is step 6; what the stream decodes from that frame is
    # g_s of the cached y_hat (up to the cache's float16).
    from sparc_stream.dataset import iter_demos

    demo = next(iter_demos(paths["val"], cameras=CAMERAS))
    image, _ = base.model.reconstruct(demo.images[CAMERAS[1]][6])
    with torch.no_grad():
        x = base.model.backbone.g_s(cache.y_hat[3, 1:2].float()).clamp(0, 1)
    ours = (x[0].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
    assert np.abs(ours.astype(int) - image.astype(int)).max() <= 2
    partners = cache.partner_rows(8)
    # Spacing 8 at stride 2: four rows back in the same episode, none in its first 8 steps.
    assert list(partners[:6]) == [-1, -1, -1, -1, 0, 1] and list(partners[10:14]) == [-1] * 4


def test_warmup_then_joint_resumes_exactly_and_ships_a_masking_model(setup):
    tmp = setup[0]
    warm = _trainer(setup, "warmup", "warm", steps=4)
    warm.run()
    assert warm.model.selector is None and [h["step"] for h in warm.history] == [0, 2, 4]

    straight = _trainer(setup, "joint", "joint_a", steps=4, init=str(tmp / "warm"), lmbda=5.0)
    straight.run()
    half = _trainer(setup, "joint", "joint_b", steps=4, init=str(tmp / "warm"), lmbda=5.0)
    half.run(until=2)  # interrupted: checkpointed at step 2
    resumed = _trainer(setup, "joint", "joint_b", steps=4, init=str(tmp / "warm"), lmbda=5.0,
                       resume=True)
    assert resumed.step == 2
    resumed.run()
    for (name, a), b in zip(straight.model.state_dict().items(),
                            resumed.model.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    with pytest.raises(ConfigError, match="--resume"):
        _trainer(setup, "joint", "joint_b", steps=4)


def test_a_trained_selector_masks_and_sparc_writes_fewer_bytes_than_its_backbone(setup):
    tmp, paths, backbone, _ = setup
    joint = _trainer(setup, "joint", "joint_rate", steps=30, lmbda=50.0, selector_lr=3e-2)
    joint.run()
    first, last = joint.history[0]["val"], joint.history[-1]["val"]
    assert np.mean(last["mask_ratio"]) > np.mean(first["mask_ratio"]) + 0.2
    path = tmp / "zoo" / "sparc-test.safetensors"
    joint.ship(path, data_key="test")
    shipped = load(str(path))
    assert shipped.manifest["selector_trained"] is True
    from sparc_stream.dataset import iter_demos

    frame = next(iter_demos(paths["val"], cameras=CAMERAS)).images[CAMERAS[0]][4]
    state = np.zeros(9, np.float32)
    masked = SparcEncoder(shipped, camera=0).encode(frame, state)
    from codec.learned import HyperpriorEncoder

    plain = HyperpriorEncoder(load(str(backbone))).encode(frame)
    assert masked.latent_bytes < plain.latent_bytes
    decoded = SparcDecoder(shipped, camera=0).decode(masked, state)
    assert decoded.shape == frame.shape

    # Offline, as the stream sends it: real bytes, a mask that is not sent, and the
    # decoder's image identical to the model's own reconstruction.
    import argparse

    from server.codec_eval import evaluate_model
    from server.policy import load_policy

    args = argparse.Namespace(spacing=8, max_demos=1, maps=tmp / "maps", maps_per_camera=1)
    policy = load_policy(setup[3])
    ours = evaluate_model(str(path), policy, [str(paths["val"])], args)
    theirs = evaluate_model(str(backbone), policy, [str(paths["val"])], args)
    assert ours["decode_mismatches"] == theirs["decode_mismatches"] == 0
    assert ours["observations"] == 3  # steps 0, 8, 16 of a 20-step demo
    assert min(ours["mask_ratio_per_camera"].values()) > 0.2
    assert max(theirs["mask_ratio_per_camera"].values()) == 0.0
    assert ours["bpp"] < theirs["bpp"]
    assert len(list((tmp / "maps").glob("*.png"))) == 6


def test_stage_options_are_checked():
    with pytest.raises(ConfigError, match="multiple of --stride"):
        SparcTrainConfig(data=["x"], spacing=7, stride=2).validate("joint")
    with pytest.raises(ConfigError, match="stage"):
        SparcTrainConfig(data=["x"]).validate("bogus")


def test_the_command_refuses_flags_its_stage_does_not_take(capsys):
    from sparc_stream.cli import main

    assert main(["train", "codec", "--stage", "backbone", "--data", "x.hdf5",
                 "--alpha", "0.3"]) == 2
    assert "--stage backbone takes no --alpha" in capsys.readouterr().err
    assert main(["train", "codec", "--stage", "warmup", "--data", "x.hdf5", "--N", "8"]) == 2
    assert "takes no --N" in capsys.readouterr().err
    assert main(["train", "codec", "--stage", "joint", "--data", "x.hdf5"]) == 2
    assert "--val-data" in capsys.readouterr().err


def test_the_ablation_switches_switch_their_ablation_on():
    """`--no-memory` once parsed as memory=False, i.e. no_memory False: the ablation ran
    as the plain model (BooleanOptionalAction reads a leading --no- as negation)."""
    import argparse

    from server.codec_train_cli import _stage_config, add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    on = _stage_config(SparcTrainConfig, parser.parse_args(
        ["--stage", "joint", "--data", "x", "--no-memory", "--no-state"]), "joint")
    off = _stage_config(SparcTrainConfig, parser.parse_args(
        ["--stage", "joint", "--data", "x", "--resume"]), "joint")
    assert (on.no_memory, on.no_state, off.no_memory, off.no_state) == (True, True, False,
                                                                         False)
    assert off.resume is True


def test_distillation_targets_are_the_policys_view_of_the_raw_frames(setup):
    from server.policy import load_policy
    from sparc_stream.dataset import iter_demos

    tmp, paths, backbone, policy_path = setup
    policy = load_policy(policy_path)
    policy.eval()
    base = load(str(backbone))
    val = latent_cache.cached(base.model, base.weights_hash, [str(paths["val"])], 2,
                              tmp / "cache")
    feats = latent_cache.teacher_features(val, policy.camera_features, "t", tmp / "cache")
    assert feats.shape[:2] == (len(val), len(CAMERAS))
    demo = next(iter_demos(paths["val"], cameras=CAMERAS))  # row 3 is step 6 of demo 0
    raw = torch.from_numpy(np.stack([demo.images[c][6] for c in CAMERAS]))[None]
    with torch.no_grad():
        expected = policy.camera_features(raw.permute(0, 1, 4, 2, 3).float() / 255.0)[0]
    torch.testing.assert_close(feats[3].float(), expected, rtol=1e-2, atol=1e-2)
    # Loaded again from disk, not recomputed.
    again = latent_cache.teacher_features(val, None, "t", tmp / "cache")
    assert torch.equal(again, feats)

    with pytest.raises(ConfigError, match="distill"):
        _trainer(setup, "warmup", "d0", steps=2, distill=1.0)
    train = latent_cache.cached(base.model, base.weights_hash, [str(paths["train"])], 2,
                                tmp / "cache")
    teacher = {id(train): latent_cache.teacher_features(train, policy.camera_features, "u",
                                                        tmp / "cache"), id(val): feats}
    cfg = SparcTrainConfig(data=[str(paths["train"])], val_data=[str(paths["val"])],
                           out=str(tmp / "d1"), batch=3, val_rows=6, steps=2, distill=0.5)
    trainer = SparcTrainer(cfg, "warmup", base, policy, train, val, teacher)
    stats = trainer.evaluate()
    assert stats["distill"] > 0
    assert stats["loss"] == pytest.approx(stats["action_loss"] + 0.5 * stats["distill"],
                                          rel=1e-5)
    # Joint training keeps the feature term beside the action loss and the rate.
    cfg = SparcTrainConfig(data=[str(paths["train"])], val_data=[str(paths["val"])],
                           out=str(tmp / "d2"), batch=3, val_rows=6, steps=2, distill=0.5,
                           lmbda=0.1)
    stats = SparcTrainer(cfg, "joint", base, policy, train, val, teacher).evaluate()
    assert stats["distill"] > 0 and stats["tilted_rate"] > 0
    assert stats["loss"] == pytest.approx(
        stats["action_loss"] + 0.5 * stats["distill"] + 0.1 * stats["tilted_rate"], rel=1e-5)
