"""The server daemon's decode errors, drop-oldest serving, policy loading and `sparc server`.

The daemon's core runs on one loopback Zenoh session; the test publishes frames
and observations on that same session (Zenoh delivers them locally) and
listens to the refresh requests and actions the server sends back.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from policy_fixtures import tiny_config
from server_rig import CAMS, image, small_policy, wait_for

from codec.registry import make_encoder
from server.daemon import main
from server.policy.checkpoint import save_policy
from server.serving import DEFAULT_POLICY, load_serving_policy
from sparc_stream import cli
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import ServerConfig
from sparc_stream.session import ZenohConfig


def test_a_stream_joined_midway_asks_for_a_refresh_and_resumes_at_it(rig_factory):
    rig = rig_factory("h264")
    encs = {c: make_encoder("h264") for c in CAMS}
    for t in range(2):  # frames the server never sees: it joins at frame 2
        for c in CAMS:
            encs[c].encode(image(t))
    for seq in range(2, 6):
        rig.obs(seq)
        for c in CAMS:
            rig.frame(c, encs[c].encode(image(seq)), seq)
    # Frame 2 of each camera hits the gap; 3..5 are dropped until a refresh frame comes.
    assert wait_for(lambda: all(rig.metrics.counter(f"dropped.awaiting_refresh.{c}") == 3
                                for c in CAMS))
    controls = rig.controls.all()
    # One request per camera: the later frames of the broken stream fall in the rate limit.
    assert sorted(c.camera for c in controls) == sorted(CAMS)
    assert all(c.kind == "refresh" and "stream_gap at frame 2" in c.reason
               and c.last_good_seq == -1 for c in controls)
    assert rig.metrics.counter(f"decode_errors.{CAMS[0]}.stream_gap") == 1
    assert rig.metrics.counter(f"gaps.frame.{CAMS[0]}") == 1
    assert rig.answered() == []
    for c in CAMS:  # the edge serves the request
        encs[c].request_refresh()
    for seq in (6, 7):  # one at a time: two ready together, the older is superseded
        rig.obs(seq)
        for c in CAMS:
            rig.frame(c, encs[c].encode(image(seq)), seq)
        assert wait_for(lambda: rig.answered() == list(range(6, seq + 1)))  # noqa: B023
    assert rig.metrics.counter(f"resumed.{CAMS[0]}") == 1
    actions = rig.actions.all()[0]
    assert actions.actions.shape == (4, 7) and actions.server_id == "s1"
    assert {"policy_ms", "queue_wait_ms", "assemble_ms", f"decode_ms.{CAMS[1]}"} <= set(
        actions.timings)


def test_while_broken_refresh_requests_repeat_at_the_configured_rate(rig_factory):
    rig = rig_factory("h264", refresh_interval_s=0.1)
    enc = make_encoder("h264")
    enc.encode(image(0))
    t0 = time.perf_counter()
    seq = 1
    while time.perf_counter() - t0 < 0.55:
        rig.obs(seq)
        rig.frame(CAMS[0], enc.encode(image(seq)), seq)
        seq += 1
        time.sleep(0.02)
    assert wait_for(lambda: rig.metrics.counter(f"dropped.awaiting_refresh.{CAMS[0]}") > 0)
    n = len(rig.controls.all())
    assert 2 <= n <= 8, n  # about one per 0.1 s over 0.55 s, never one per frame (~25)


def test_a_corrupt_or_desynced_frame_is_dropped_and_a_refresh_asked(rig_factory):
    rig = rig_factory("h264")
    encs = {c: make_encoder("h264") for c in CAMS}
    rig.obs(0)
    for c in CAMS:
        rig.frame(c, encs[c].encode(image(0)), 0)
    assert wait_for(lambda: rig.answered() == [0])
    rig.obs(1)
    bad = encs[CAMS[0]].encode(image(1))
    rig.frame(CAMS[0], dataclasses.replace(bad, state_checksum=bad.state_checksum ^ 1), 1)
    rig.frame(CAMS[1], encs[CAMS[1]].encode(image(1)), 1)
    assert wait_for(lambda: len(rig.controls.all()) == 1)
    (ctl,) = rig.controls.all()
    assert ctl.camera == CAMS[0] and "state_mismatch" in ctl.reason and ctl.last_good_seq == 0
    assert rig.metrics.counter(f"decode_errors.{CAMS[0]}.state_mismatch") == 1
    assert wait_for(lambda: rig.metrics.counter("dropped.obs_decode_failed") == 1)


def test_garbage_payload_is_counted_as_corrupt(rig_factory):
    rig = rig_factory("jpeg")
    good = make_encoder("jpeg").encode(image(0))
    rig.obs(0)
    rig.frame(CAMS[0], dataclasses.replace(good, payload=b"\xff\xd8 not a jpeg"), 0)
    rig.frame(CAMS[1], good, 0)
    assert wait_for(lambda: rig.metrics.counter(f"decode_errors.{CAMS[0]}.corrupt") == 1)
    assert wait_for(lambda: [c.camera for c in rig.controls.all()] == [CAMS[0]])
    rig.obs(1)  # every jpeg frame is a refresh frame: the next one decodes
    for c in CAMS:
        rig.frame(c, good, 1)
    assert wait_for(lambda: rig.answered() == [1])


def test_frames_of_another_codec_are_refused_and_logged_once_per_n(rig_factory, caplog):
    rig = rig_factory("h264", mismatch_log_every=3)
    jpeg = make_encoder("jpeg")
    for seq in range(7):
        rig.obs(seq)
        rig.frame(CAMS[0], jpeg.encode(image(seq)), seq)
    assert wait_for(lambda: rig.metrics.counter(f"refused.model_mismatch.{CAMS[0]}") == 7)
    refusals = [r for r in caplog.records if "refusing frame" in r.getMessage()]
    assert [r.levelno for r in refusals] == [logging.ERROR] * 3  # the 1st, 3rd and 6th
    assert "codec='jpeg'" in refusals[0].getMessage()
    assert "decoder is codec='h264'" in refusals[0].getMessage()
    assert rig.controls.all() == []  # a refresh cannot cure a model mismatch
    h264 = {c: make_encoder("h264") for c in CAMS}
    rig.obs(10)
    for c in CAMS:
        rig.frame(c, h264[c].encode(image(10)), 10)
    assert wait_for(lambda: rig.answered() == [10])  # and it keeps serving


class SlowDecoder:
    """A real decoder that takes 40 ms more per frame than the frames come."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def decode(self, frame, state=None):
        time.sleep(0.04)
        return self.inner.decode(frame, state)


def test_an_overloaded_decoder_skips_ahead_instead_of_queueing(rig_factory):
    rig = rig_factory("h264", wrap=SlowDecoder, max_obs_age_s=0.3, refresh_interval_s=0.05)
    encs = {c: make_encoder("h264") for c in CAMS}
    served = 0  # refresh requests this test, playing the edge, has served
    t0 = time.perf_counter()
    for seq in range(60):  # 120 frames in 0.6 s; decoding each would take 4.8 s
        requests = rig.controls.all()
        for ctl in requests[served:]:
            encs[ctl.camera].request_refresh()
        served = len(requests)
        rig.obs(seq)
        for c in CAMS:
            rig.frame(c, encs[c].encode(image(seq)), seq)
        time.sleep(0.01)
    assert wait_for(lambda: rig.daemon._inbox.empty() and rig.daemon._assembler.queued() == 0)
    drained = time.perf_counter() - t0
    assert drained < 3.5, drained  # not the 4.8 s a decoder that never skips would need
    assert all(rig.metrics.counter(f"dropped.stale.{c}") > 0 for c in CAMS)
    assert all(rig.metrics.counter(f"resumed.{c}") > 0 for c in CAMS)  # at refresh frames
    answered = rig.answered()
    assert answered and answered == sorted(answered) and len(answered) < 60


class GatedPolicy:
    """The small policy, held at a gate so observations pile up behind it."""

    def __init__(self) -> None:
        self.inner = small_policy()
        self.cameras = self.inner.cameras
        self.gate = threading.Event()
        self.entered = threading.Event()

    def infer(self, observation):
        self.entered.set()
        self.gate.wait(10)
        return self.inner.infer(observation)


def test_the_policy_runs_on_the_newest_observation_only(rig_factory):
    policy = GatedPolicy()
    rig = rig_factory("jpeg", policy=policy)
    enc = make_encoder("jpeg")

    def send(seq: int) -> None:
        rig.obs(seq)
        for c in CAMS:
            rig.frame(c, enc.encode(image(seq)), seq)

    send(0)
    assert policy.entered.wait(10)  # the policy is busy with obs 0
    for seq in range(1, 6):
        send(seq)
    assert wait_for(lambda: rig.metrics.counter("observations_complete") == 6)
    policy.gate.set()
    assert wait_for(lambda: rig.answered() == [0, 5])  # 1..4 were superseded, never served
    assert rig.metrics.counter("dropped.obs_superseded") == 4
    time.sleep(0.2)
    assert rig.answered() == [0, 5]


def test_committed_actions_reach_a_delay_aware_policy_and_are_refused_by_others(
        rig_factory):
    """The robot's committed prefix comes back as the chunk's first actions from a policy
    trained for it (which says how many it takes); a lockstep-only policy refuses it,
    counted, and keeps serving observations without one."""
    import torch

    from server.policy.flow import FlowPolicy

    torch.manual_seed(0)
    aware = FlowPolicy(tiny_config(cameras=CAMS, n_layers=1, flow_steps=2, chunk_size=8,
                                   max_delay=3)).eval()
    committed = np.linspace(-0.5, 0.5, 14, dtype=np.float32).reshape(2, 7)
    enc = make_encoder("jpeg")
    for policy, seqs in ((aware, (0, 1)), (small_policy(), (0, 1, 2))):
        rig = rig_factory("jpeg", policy=policy)
        for seq in seqs:
            rig.obs(seq, committed if seq == 1 else None)
            for c in CAMS:
                rig.frame(c, enc.encode(image(seq)), seq)
            time.sleep(0.3)
        if policy is aware:
            assert wait_for(lambda: rig.answered() == [0, 1])  # noqa: B023
            answer = rig.actions.all()[1]
            np.testing.assert_allclose(answer.actions[:2], committed, atol=1e-5)
            assert answer.max_committed == 3
        else:
            assert wait_for(lambda: rig.answered() == [0, 2])  # noqa: B023
            assert rig.metrics.counter("policy_errors.PolicyInputError") == 1
            assert rig.actions.all()[0].max_committed == 0


# ------------------------------------------------------------------ start-up and CLI


def test_without_the_shipped_policy_the_server_names_the_missing_file(caplog, tmp_path,
                                                                      monkeypatch):
    caplog.set_level(logging.ERROR)
    missing = tmp_path / "zoo" / "default_policy.safetensors"
    monkeypatch.setattr("server.serving.DEFAULT_POLICY", missing)
    assert main(ServerConfig(codec="jpeg")) == 2
    assert f"no policy weights at {missing}" in caplog.text
    assert "sparc train policy" in caplog.text


def test_the_shipped_policy_loads_and_matches_its_manifest():
    if not DEFAULT_POLICY.exists():
        pytest.fail(f"{DEFAULT_POLICY} is not shipped")
    policy = load_serving_policy(ServerConfig())
    manifest = json.loads(DEFAULT_POLICY.with_suffix(".json").read_text())
    assert policy.weights_hash.startswith(manifest["weights_hash"][:12])
    assert policy.cameras == tuple(manifest["config"]["cameras"])
    reports = manifest["evaluation"]
    assert reports and all(r["tasks"] for r in reports)
    assert DEFAULT_POLICY.stat().st_size <= 20 * 2**20


def test_a_policy_checkpoint_loads_with_inference_options(tmp_path):
    path = save_policy(small_policy(), tmp_path / "p.safetensors")
    cfg = ServerConfig(cameras=CAMS, policy_path=str(path), policy_options={"flow_steps": 3})
    policy = load_serving_policy(cfg)
    assert policy.cameras == CAMS and policy.config.flow_steps == 3
    with pytest.raises(ConfigError, match=r"policy option\(s\) \['temperature'\] unknown"):
        load_serving_policy(dataclasses.replace(cfg, policy_options={"temperature": 1}))
    with pytest.raises(ConfigError, match="no policy weights at .*missing.safetensors"):
        load_serving_policy(dataclasses.replace(
            cfg, policy_path=str(tmp_path / "missing.safetensors")))
    with pytest.raises(ConfigError, match="policy='openpi' is not one of"):
        load_serving_policy(dataclasses.replace(cfg, policy="openpi"))


def test_start_up_errors_are_reported_not_raised(caplog):
    caplog.set_level(logging.ERROR)
    policy = small_policy()
    assert main(ServerConfig(cameras=(CAMS[0],), codec="jpeg"), policy=policy) == 2
    assert "not in --cameras" in caplog.text
    assert main(ServerConfig(cameras=CAMS, codec="jpeg", codec_options={"quality": 5}),
                policy=policy) == 2
    assert "takes no option(s) ['quality']" in caplog.text
    assert main(ServerConfig(cameras=CAMS, codec="webm"), policy=policy) == 2
    assert "unknown codec 'webm'" in caplog.text


def _missing_cuda_device() -> str:
    import torch

    # Without CUDA "cuda" is missing; with it, the index one past the last device.
    return f"cuda:{torch.cuda.device_count()}" if torch.cuda.is_available() else "cuda"


def test_a_device_this_machine_lacks_is_refused_before_loading(tmp_path):
    path = save_policy(small_policy(), tmp_path / "p.safetensors")
    cfg = ServerConfig(cameras=CAMS, policy_path=str(path))
    with pytest.raises(ConfigError, match="CUDA|CUDA device"):
        load_serving_policy(dataclasses.replace(cfg, device=_missing_cuda_device()))
    with pytest.raises(ConfigError, match="not a torch device"):
        load_serving_policy(dataclasses.replace(cfg, device="gpu0"))
    assert load_serving_policy(dataclasses.replace(cfg, device="cpu")).cameras == CAMS


def test_sparc_server_device_without_cuda_is_an_error_line_not_a_traceback(tmp_path):
    path = save_policy(small_policy(), tmp_path / "p.safetensors")
    out = subprocess.run(
        [sys.executable, "-m", "sparc_stream.cli", "server", "--device", _missing_cuda_device(),
         "--policy-path", str(path), "--cameras", *CAMS, "--codec", "jpeg",
         "--no-multicast-scouting"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    assert "server: device=" in out.stderr


def test_sparc_server_help_lists_every_option(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["server", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    names = [f.name for f in dataclasses.fields(ServerConfig) if f.name != "zenoh"]
    names += [f.name for f in dataclasses.fields(ZenohConfig)]
    for name in names:
        assert "--" + name.replace("_", "-") in text, name
