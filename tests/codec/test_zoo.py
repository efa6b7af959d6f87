"""The model zoo loads only weights that are what their manifest claims (issue 10, item 4)."""

from __future__ import annotations

import json
import logging
import types

import pytest
import torch
from safetensors.torch import load_file, save_file

from codec.streams import open_decoders
from codec.zoo import (
    ZOO_DIR,
    ModelNotFound,
    WeightsMismatch,
    initial_model,
    load,
    save,
    weights_hash,
)
from server.daemon import main as server_main
from sparc_stream.daemon_config import ServerConfig


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("zoo") / "hp.safetensors"
    lm = initial_model("hyperprior")
    want = save(lm.model, path, {"model_id": "hp-test", "trained": False})
    return path, want


def _manifest(name):
    return json.loads((ZOO_DIR / f"{name}.json").read_text())


CODECS = sorted(p.stem for p in ZOO_DIR.glob("*.json") if "alias" not in _manifest(p.stem)
                and _manifest(p.stem).get("kind") != "temporal-prior")


@pytest.mark.parametrize("name", CODECS)
def test_the_shipped_models_hash_to_their_manifests(name):
    lm = load(name)
    assert lm.weights_hash == _manifest(name)["weights_hash"] and lm.manifest["trained"]


def test_a_loaded_model_codes_around_the_medians_its_weights_carry(saved):
    """Found again at load, the medians came out 1.5e-8 off the shipped ones on another
    CPU: the composed model's hash no longer matched, and two ends on two machines
    would quantize around different medians. A loaded model keeps its own."""
    path, _ = saved
    stored = load_file(str(path))
    key = "backbone.entropy_bottleneck.medians"
    shifted = {**stored, key: stored[key] + 0.25}  # not where a bisection would land
    moved = path.with_name("moved.safetensors")
    save_file(shifted, str(moved))
    manifest = json.loads(path.with_suffix(".json").read_text())
    moved.with_suffix(".json").write_text(json.dumps(
        {**manifest, "weights_hash": weights_hash(shifted)}))
    lm = load(str(moved))
    assert torch.equal(lm.model.state_dict()[key], shifted[key])
    lm.model.update()  # what training does before it saves: found again
    assert not torch.equal(lm.model.state_dict()[key], shifted[key])


def test_a_temporal_prior_is_not_a_codec_but_composes_one():
    with pytest.raises(ModelNotFound, match="temporal prior, not a codec.*sparc-temporal-pq1-q1"):
        load("temporal-prior-pq1")
    composed = load("sparc-temporal-pq1-q1")
    assert composed.model.temporal is not None
    assert composed.weights_hash != load("sparc-pq1-q1").weights_hash  # the prior is part of it


def test_a_saved_model_loads_with_its_hash(saved):
    path, want = saved
    lm = load(str(path))
    assert lm.weights_hash == want and lm.model_id == "hp-test"


def test_a_missing_name_or_path_is_an_error_naming_it(tmp_path):
    with pytest.raises(ModelNotFound, match=r"no codec weights at .*codec/zoo/hyperprio\."):
        load("hyperprio")  # a typo: no silent random model any more
    missing = tmp_path / "runs" / "hyperprior.safetensors"
    with pytest.raises(ModelNotFound, match=f"no codec weights at {missing}"):
        load(str(missing))
    with pytest.raises(ModelNotFound, match="neither a zoo name nor a .safetensors file"):
        load(str(tmp_path / "runs" / "hyperprior"))
    with pytest.raises(ModelNotFound, match=f"no codec weights at {missing}"):
        open_decoders("hyperprior", ("agentview",), {}, str(missing))


def test_the_server_refuses_to_start_on_missing_weights(tmp_path, caplog):
    caplog.set_level(logging.ERROR)
    missing = tmp_path / "typo.safetensors"
    cfg = ServerConfig(codec="hyperprior", codec_weights=str(missing))
    policy = types.SimpleNamespace(cameras=cfg.cameras)  # start-up fails before it is used
    assert server_main(cfg, policy=policy) == 2
    assert f"no codec weights at {missing}" in caplog.text


def test_tampered_weights_are_refused(saved, tmp_path):
    path, want = saved
    state = load_file(str(path))
    name = sorted(state)[0]
    state[name] = state[name] + torch.finfo(state[name].dtype).eps  # one tensor nudged
    bad = tmp_path / "hp.safetensors"
    save_file(state, str(bad))
    bad.with_suffix(".json").write_text(path.with_suffix(".json").read_text())
    with pytest.raises(WeightsMismatch, match=f"{bad}: weights hash .* differs from '{want}'"):
        load(str(bad))


def test_a_manifest_without_a_hash_or_a_garbage_file_is_refused(saved, tmp_path):
    path, _ = saved
    bare = tmp_path / "bare.safetensors"
    bare.write_bytes(path.read_bytes())
    manifest = json.loads(path.with_suffix(".json").read_text())
    del manifest["weights_hash"]
    bare.with_suffix(".json").write_text(json.dumps(manifest))
    with pytest.raises(ModelNotFound, match="bare.json: not a codec manifest"):
        load(str(bare))
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a tensor file")
    junk.with_suffix(".json").write_text(path.with_suffix(".json").read_text())
    with pytest.raises(ModelNotFound, match="junk.safetensors: not a safetensors file"):
        load(str(junk))


def test_the_default_sparc_is_an_alias_of_a_trained_ladder_point():
    from codec.zoo import alias_of, load

    target = alias_of("sparc")
    assert target is not None and target.startswith(("sparc-q", "sparc-temporal-q",
                                                     "sparc-temporal-pq"))
    assert load(target).manifest["selector_trained"] is True
    assert load("sparc").weights_hash == load(target).weights_hash
    assert alias_of("hyperprior") is None


def test_an_alias_that_leads_back_to_itself_is_an_error_not_a_recursion(tmp_path, monkeypatch):
    import codec.zoo

    monkeypatch.setattr(codec.zoo, "ZOO_DIR", tmp_path)
    (tmp_path / "a.json").write_text('{"alias": "b"}')
    (tmp_path / "b.json").write_text('{"alias": "a"}')
    (tmp_path / "c.json").write_text('{"alias": "c"}')
    with pytest.raises(ModelNotFound, match="zoo loop: a -> b -> a"):
        load("a")
    with pytest.raises(ModelNotFound, match="zoo loop: c -> c"):
        load("c")
