"""`sparc eval`: its statistics, and one short closed-loop episode in MuJoCo (marked `sim`)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from policy_fixtures import tiny_config

from server.policy.checkpoint import save_policy
from server.policy.flow import FlowPolicy
from sim_client.evaluate import (
    EvalError,
    add_arguments,
    format_table,
    load_eval_policy,
    parse_codec_options,
    wilson_interval,
)


@pytest.mark.parametrize("k, n, lo, hi", [
    (5, 10, 0.2366, 0.7634),  # textbook values of the Wilson score interval
    (0, 10, 0.0, 0.2775),
    (10, 10, 0.7225, 1.0),
    (45, 50, 0.7864, 0.9565),
])
def test_wilson_interval(k, n, lo, hi):
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=5e-4)


def test_wilson_interval_refuses_impossible_counts():
    with pytest.raises(EvalError):
        wilson_interval(11, 10)


def test_codec_options_parse_as_yaml_scalars():
    assert parse_codec_options(["quality=50", "preset=ultrafast", "lossless=true",
                                "scale=0.5"]) == {
        "quality": 50, "preset": "ultrafast", "lossless": True, "scale": 0.5}
    with pytest.raises(EvalError, match="key=value"):
        parse_codec_options(["quality"])


def test_table_shows_rates_and_intervals():
    lo, hi = wilson_interval(9, 10)
    table = format_table({"lift": {"successes": 9, "episodes": 10, "success_rate": 0.9,
                                   "wilson95": [lo, hi], "mean_bpp": 0.25}}, with_bpp=True)
    assert "9/10" in table and "90.0%" in table and f"{100 * lo:.1f}" in table
    assert "0.2500" in table


@pytest.mark.sim
def test_one_short_episode_through_a_codec(tmp_path):
    torch.manual_seed(0)
    policy = FlowPolicy(tiny_config(image_size=128, input_size=32))
    path = save_policy(policy, tmp_path / "p.safetensors")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "eval.json"
    args = parser.parse_args(["--policy", str(path), "--task", "lift", "--episodes", "1",
                              "--max-steps", "8", "--execute", "8", "--codec", "jpeg",
                              "--codec-option", "quality=50", "--json", str(out)])
    from sim_client.evaluate import run

    assert run(args) == 0
    report = json.loads(out.read_text())
    lift = report["tasks"]["lift"]
    assert lift["episodes"] == 1 and lift["seeds"] == [42, 42]
    episode = lift["per_episode"][0]
    assert episode["inferences"] == 1 and 1 <= episode["steps"] <= 8
    # One observation, three cameras, each a real JPEG of a 128x128 frame.
    assert lift["frames_coded"] == 3
    assert 0.0 < lift["mean_bpp"] < 24.0
    # JPEG's latent is its whole payload; a learned codec's bpp leaves its header out.
    assert lift["mean_payload_bytes"] == lift["mean_bpp"] * 128 * 128 / 8
    assert report["weights_hash"] == policy.weights_hash


def test_codec_options_nobody_takes_are_refused():
    from sim_client.evaluate import CodecStreams

    with pytest.raises(EvalError, match="qualty"):
        CodecStreams("jpeg", {"qualty": 50}, ("agentview",))
    streams = CodecStreams("jpeg", {"quality": 50}, ("agentview", "sideview"))
    assert set(streams.encoders) == {"agentview", "sideview"}


def test_codec_stream_counters_start_anew_per_task():
    from codec.baselines.synthetic import synthetic_frame
    from sim_client.evaluate import CodecStreams
    from sparc_stream.types import Observation

    streams = CodecStreams("jpeg", {"quality": 50}, ("agentview", "sideview"))
    obs = Observation(images={c: synthetic_frame(64, 64) for c in streams.encoders},
                      state=torch.zeros(9).numpy(), instruction="lift")
    assert streams.roundtrip(obs).images["sideview"].shape == (64, 64, 3)
    assert len(streams.bits) == len(streams.payload_bytes) == 2 and min(streams.bits) > 0
    streams.reset_counters()
    assert streams.bits == [] and streams.payload_bytes == []


class _StepCounter:
    """The sim's edge in a replay test: records the actions it is given, never succeeds."""

    def __init__(self):
        self.actions: list[float] = []

    def reset(self, seed):
        self.actions = []

    def observe(self, with_images=True):
        from sparc_stream.types import Observation

        return Observation(images={}, state=np.zeros(9, np.float32), instruction="")

    def step(self, action):
        self.actions.append(float(action[0]))

    def success(self):
        return False


class _NumberedChunks:
    """Answers call k with actions 100 k + i (i = index in the chunk); keeps what it saw."""

    chunk_size, max_delay = 16, 4

    def __init__(self):
        self.calls, self.committed = 0, []

    def infer(self, obs):
        from sparc_stream.types import ActionChunk

        self.committed.append(None if obs.committed is None else obs.committed[:, 0].tolist())
        actions = np.zeros((16, 7), np.float32)
        actions[:, 0] = 100 * self.calls + np.arange(16)
        self.calls += 1
        return ActionChunk(actions=actions)


@pytest.mark.parametrize("delay", [0, 2])
def test_delayed_replay_executes_the_committed_prefix_then_the_new_chunk(delay):
    from sim_client.evaluate import run_episode

    env, policy = _StepCounter(), _NumberedChunks()
    run_episode(env, policy, seed=0, execute=4, max_steps=12, delay=delay, pass_committed=True)
    if delay == 0:
        assert env.actions == [0, 1, 2, 3, 100, 101, 102, 103, 200, 201, 202, 203]
        assert policy.committed == [None, [], []]
    else:
        # Step s + i of a chunk observed at step s is its index i; the first chunk is awaited.
        assert env.actions == [0, 1, 2, 3, 4, 5, 102, 103, 104, 105, 202, 203]
        assert policy.committed == [None, [4, 5], [104, 105]]


def test_codec_streams_open_the_weights_they_are_given():
    from codec.zoo import load
    from sim_client.evaluate import CodecStreams

    streams = CodecStreams("hyperprior", {"weights": "hyperprior"}, ("agentview",))
    assert streams.encoders["agentview"].model_id == load("hyperprior").model_id
    # The report names the weights, not only the zoo name, which may later point elsewhere.
    assert streams.identity() == {"name": "hyperprior", "options": {"weights": "hyperprior"},
                                  "model": load("hyperprior").model_id,
                                  "weights_hash": load("hyperprior").weights_hash}
    assert CodecStreams("jpeg", {"quality": 50}, ("agentview",)).identity()["weights_hash"] == ""
    with pytest.raises(EvalError, match="no-such-model"):
        CodecStreams("hyperprior", {"weights": "no-such-model"}, ("agentview",))


class _SmallChunks(_NumberedChunks):
    """Answers call k with actions 0.1 k + 0.01 i in dim 0, within the action range."""

    def infer(self, obs):
        chunk = super().infer(obs)
        chunk.actions[:, 0] = 0.1 * (self.calls - 1) + 0.01 * np.arange(16)
        chunk.actions[:, 6] = 1.0
        return chunk


def test_a_reanchored_replay_shifts_each_chunk_for_its_committed_prefix():
    from sim_client.evaluate import run_episode

    env, policy = _StepCounter(), _SmallChunks()
    run_episode(env, policy, seed=0, execute=4, max_steps=12, delay=2, pass_committed=True,
                reanchor=True)
    # chunk 1's rows 0, 1 (0.10 + 0.11) against the committed 0.04 + 0.05: +0.12 once, on
    # row 2; chunk 2's rows 0, 1 (0.41) against chunk 1's rows 4, 5 (0.29): +0.12 on row 2
    assert env.actions == pytest.approx([0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.24, 0.13,
                                         0.14, 0.15, 0.34, 0.23])
    assert policy.committed[2] == pytest.approx([0.14, 0.15])


def test_a_slowed_replay_executes_each_chunk_stretched():
    from sim_client.evaluate import run_episode

    env, policy = _StepCounter(), _SmallChunks()
    run_episode(env, policy, seed=0, execute=4, max_steps=8, slowdown=2.0)
    # each planned row in two halves: 2 planned rows per 4 executed, then the next chunk
    assert env.actions == pytest.approx([0, 0, 0.005, 0.005, 0.05, 0.05, 0.055, 0.055])


def test_the_protocol_counts_execute_and_delay_in_stretched_rows():
    from sim_client.evaluate import add_protocol_arguments, check_protocol

    parser = argparse.ArgumentParser()
    add_protocol_arguments(parser)
    policy = _NumberedChunks()
    args = parser.parse_args(["--execute", "16", "--delay", "12", "--slowdown", "2"])
    check_protocol(args, policy)  # 28 rows of the 32 a stretched chunk has
    assert args.pass_committed is False  # the policy's prefix is in its own steps
    with pytest.raises(EvalError, match="chunk size 32"):
        check_protocol(parser.parse_args(["--execute", "20", "--delay", "14",
                                          "--slowdown", "2"]), policy)
    with pytest.raises(EvalError, match="chunk size 16"):
        check_protocol(parser.parse_args(["--execute", "16", "--delay", "12"]), policy)
    with pytest.raises(EvalError, match="own steps"):
        check_protocol(parser.parse_args(["--delay", "2", "--committed", "pass",
                                          "--slowdown", "2"]), policy)
    with pytest.raises(EvalError, match=">= 1"):
        check_protocol(parser.parse_args(["--slowdown", "0.5"]), policy)


class _AskedAt(_NumberedChunks):
    """Also keeps how many steps the env had run at each call."""

    def __init__(self, env):
        super().__init__()
        self.env, self.asked_at = env, []

    def infer(self, obs):
        self.asked_at.append(len(self.env.actions))
        return super().infer(obs)


def test_the_queued_replay_plays_the_real_time_robots_loop():
    from sim_client.evaluate import run_queued_episode

    env = _StepCounter()
    policy = _AskedAt(env)
    run_queued_episode(env, policy, seed=0, max_steps=20, delay=0, reanchor=False)
    assert env.actions == [*range(8), *range(100, 108), 200, 201, 202, 203]  # lockstep's
    env = _StepCounter()
    policy = _AskedAt(env)
    run_queued_episode(env, policy, seed=0, max_steps=24, delay=4, reanchor=False)
    # 4 steps standing still for the first chunk, played from row 0; asked again with 8
    # actions queued (the threshold), answered 4 actions later: from row 4 on
    assert env.actions == [0.0] * 4 + [*range(12), *range(104, 112)]
    assert policy.asked_at == [0, 12, 20]


def test_the_queued_replay_spaces_observations_in_flight_by_executed_actions():
    from sim_client.evaluate import run_queued_episode

    env = _StepCounter()
    policy = _AskedAt(env)
    run_queued_episode(env, policy, seed=0, max_steps=40, delay=8, max_in_flight=2,
                       reanchor=False)
    # nothing new to show while standing still for the first chunk (steps 0-7): asked
    # again with 9 queued (the round trip and a margin), then 4 executed actions (8 / 2)
    # apart, each answer played from row 8 on until the next one's
    assert policy.asked_at[:4] == [0, 15, 19, 23]
    assert env.actions[:8] == [0.0] * 8
    assert env.actions[8:31] == [*range(15), *range(108, 112), *range(208, 212)]


class _ClosesFromTheSecond(_AskedAt):
    """Numbered chunks whose gripper stays open in the first and closes in every later one."""

    def infer(self, obs):
        chunk = super().infer(obs)
        chunk.actions[:, -1] = -1.0 if self.calls == 1 else 1.0
        return chunk


def test_the_queued_replay_looks_before_a_gripper_change_from_an_older_pose():
    from sim_client.evaluate import run_queued_episode

    env = _StepCounter()
    policy = _ClosesFromTheSecond(env)
    run_queued_episode(env, policy, seed=0, max_steps=32, delay=4, reanchor=False)
    # the second chunk (asked at 12, from row 4 at 16) would close the gripper from a
    # 4-step-old pose: the robot stops at 16, asks again at 17 and plays the third chunk,
    # a plan of the still pose, from its row 0 at 21
    assert policy.asked_at[:3] == [0, 12, 17]
    assert env.actions[:21] == [0.0] * 4 + [*range(12)] + [0.0] * 5
    assert env.actions[21:25] == [200, 201, 202, 203]
    env = _StepCounter()
    policy = _ClosesFromTheSecond(env)
    run_queued_episode(env, policy, seed=0, max_steps=32, delay=4, reanchor=False,
                       look_before_grip=False)
    assert env.actions[16:20] == [104, 105, 106, 107]  # closes on the older plan


def test_the_queued_replay_takes_delays_the_chunk_outlasts():
    from sim_client.evaluate import add_protocol_arguments, check_protocol

    parser = argparse.ArgumentParser()
    add_protocol_arguments(parser)
    policy = _NumberedChunks()
    check_protocol(parser.parse_args(["--queue", "--delay", "12", "--max-in-flight", "3"]),
                   policy)
    with pytest.raises(EvalError, match="chunk size 16"):
        check_protocol(parser.parse_args(["--queue", "--delay", "16"]), policy)
    with pytest.raises(EvalError, match="0 .auto. or more"):
        check_protocol(parser.parse_args(["--queue", "--max-in-flight", "-1"]), policy)
    with pytest.raises(EvalError, match="no --slowdown"):
        check_protocol(parser.parse_args(["--queue", "--guidance", "rtc"]), policy)


def test_eval_takes_the_flow_steps_it_is_given_and_refuses_none(tmp_path):
    """`sparc eval --flow-steps N` samples with N Euler steps (the server's
    ``--policy-options flow_steps=N``); a count that integrates nothing is refused."""
    from sparc_stream.config import ConfigError

    torch.manual_seed(0)
    path = save_policy(FlowPolicy(tiny_config(flow_steps=4)), tmp_path / "p.safetensors")
    assert load_eval_policy(str(path)).config.flow_steps == 4
    fewer = load_eval_policy(str(path), flow_steps=2)
    assert fewer.config.flow_steps == 2
    calls = []
    fewer.velocity = lambda *a, _v=fewer.velocity: calls.append(1) or _v(*a)
    cfg = fewer.config
    images = torch.rand(1, len(cfg.cameras), 3, cfg.image_size, cfg.image_size)
    fewer.sample(images, torch.zeros(1, cfg.state_dim),
                 torch.zeros(1, cfg.max_instruction_tokens, dtype=torch.long))
    assert len(calls) == 2
    with pytest.raises(ConfigError, match="flow_steps"):
        load_eval_policy(str(path), flow_steps=0)
