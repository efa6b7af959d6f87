"""`sparc corrections` on a recorded Lift demo: the replay, the branches, the labels."""

import copy

import h5py
import numpy as np
import pytest

pytest.importorskip("robosuite")  # conftest.py set MUJOCO_GL and NUMBA_DISABLE_JIT first

from server import DEFAULT_POLICY  # noqa: E402
from server.policy import load_policy  # noqa: E402
from sim_client.corrections import KINDS, CorrectionsConfig, correct_demo  # noqa: E402
from sim_client.envs import make_env  # noqa: E402
from sim_client.experts import Expert  # noqa: E402
from sparc_stream.cli import main  # noqa: E402
from sparc_stream.config import ConfigError  # noqa: E402
from sparc_stream.dataset import read_demos, read_env_args  # noqa: E402

pytestmark = pytest.mark.sim

GAIN = 0.5


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "lift.hdf5"
    # Not the default gain: the replay must take the recorded one from the file.
    assert main(["record", "--task", "lift", "--episodes", "1", "--out", str(out),
                 "--seed-base", "1000", "--gain", str(GAIN)]) == 0
    (demo,) = read_demos(out)
    with h5py.File(out, "r") as f:
        states = np.asarray(f["data"][demo.name]["states"])
    return demo, states, out


@pytest.fixture(scope="module")
def envs():
    pair = [make_env("lift", image_size=128, seed=0, render=False) for _ in range(2)]
    yield pair
    for env in pair:
        env.close()


def test_a_snapshot_continues_in_another_env(envs):
    env, other = envs
    env.reset(1000)
    expert = Expert("lift", 1000)
    for _ in range(15):
        env.step(expert.act(env))
    other.reset(7)  # another episode: all of it must be overwritten
    other.restore(env.snapshot())
    twin = copy.deepcopy(expert)
    for _ in range(12):
        env.step(expert.act(env))
        other.step(twin.act(other))
        assert np.linalg.norm(env.eef_pose()[0] - other.eef_pose()[0]) < 1e-3
    np.testing.assert_allclose(env.state(), other.state(), atol=1e-3)


def test_a_copied_expert_keeps_its_own_phase_targets(envs):
    env, _ = envs
    env.reset(1000)
    expert = Expert("lift", 1000)
    expert.act(env)
    twin = copy.deepcopy(expert)
    for phase in twin.phases:  # evaluate every target of the copy, from here
        phase.target(env)
    starts = [getattr(p.target, "start", None) for p in expert.phases]
    assert any(hasattr(p.target, "start") for p in expert.phases)
    assert all(s is None for s in starts)  # the original's "from here" targets are unset


def test_corrections_label_with_the_experts_rows_from_where_the_prefix_leaves(recorded, envs):
    demo, states, path = recorded
    env, branch = envs
    policy = load_policy(DEFAULT_POLICY)
    cfg = CorrectionsConfig(data=["x"], max_delay=4, every=5)
    c = correct_demo(env, branch, policy, demo, states, cfg, policy.chunk_size,
                     gain=read_env_args(path)["expert_gain"])
    assert read_env_args(path)["expert_gain"] == GAIN
    np.testing.assert_array_equal(c.step, np.arange(0, len(demo), 5))
    assert c.actions.shape == (len(c.step), policy.chunk_size, 7)
    assert 1 <= c.delay.min() and c.delay.max() <= 4
    assert set(c.kind) <= set(range(len(KINDS))) and len(set(c.kind)) > 1
    for i in np.flatnonzero(c.kind == KINDS.index("hold")):
        assert not c.actions[i, :c.delay[i], :6].any()  # the arm held still
    # Each label is what the expert, run straight from the reset, does after the prefix.
    i = int(np.argmax(c.step >= 10))
    step, d = int(c.step[i]), int(c.delay[i])
    env.reset(int(demo.seed))
    expert = Expert("lift", int(demo.seed), GAIN)
    expert.reset(env)
    for _ in range(step):
        env.step(expert.act(env))
    for action in c.actions[i, :d]:
        env.step(action)
    for row in c.actions[i, d:d + 4]:
        action = expert.act(env)
        np.testing.assert_allclose(row, action, atol=2e-3)
        env.step(action)


def test_a_replay_that_leaves_the_recording_is_refused(recorded, envs):
    demo, states, _ = recorded
    bent = states.copy()
    bent[12, 1] += 0.01
    with pytest.raises(ConfigError, match="left the recorded trajectory at step 12"):
        correct_demo(*envs, load_policy(DEFAULT_POLICY), demo, bent,
                     CorrectionsConfig(data=["x"], every=50), 16, gain=GAIN)


def test_a_resumed_expert_picks_up_where_the_robot_is(envs):
    env, _ = envs
    env.reset(1000)
    fresh = Expert("lift", 1)
    fresh.resume(env)
    assert fresh.phase == "approach"  # nothing in hand: the task from the start
    driver = Expert("lift", 1000)
    driver.reset(env)
    seen = {}
    while driver.phase != "done" and env.steps < 120:
        env.step(driver.act(env))
        if driver.phase in ("grasp", "lift") and driver.phase not in seen:
            resumed = Expert("lift", 2)
            resumed.resume(env)
            seen[driver.phase] = resumed.phase
    # Fingers around the cube, still open: close them; closed on it: carry it.
    assert seen["lift"] == "lift"
    assert seen["grasp"] in ("grasp", "lift")


def test_dagger_labels_every_observation_the_policy_reaches(envs):
    from sim_client.dagger import rollout

    policy = load_policy(DEFAULT_POLICY)
    render = make_env("lift", image_size=policy.image_size, seed=0)
    try:
        r = rollout(render, envs[1], policy, seed=42, delay=0, execute=8)
        assert r.success  # the shipped policy lifts this cube in lockstep
        m = len(r.state)
        assert r.actions.shape == (m, policy.chunk_size, 7) and not r.delays.any()
        assert all(im.shape == (m, 128, 128, 3) for im in r.images.values())
        render.reset(42)
        expert = Expert("lift", 42)
        expert.resume(render)
        np.testing.assert_allclose(r.actions[0, 0], expert.act(render), atol=1e-5)
        assert np.abs(r.actions[1:, :, :3]).sum() > 0  # the expert moves, chunk after chunk
    finally:
        render.close()


def test_dagger_queue_labels_what_the_real_time_robot_sends(envs):
    from sim_client.dagger import queued_rollout
    from sim_client.evaluate import run_queued_episode

    policy = load_policy(DEFAULT_POLICY)
    render = make_env("lift", image_size=policy.image_size, seed=0)
    try:
        r = queued_rollout(render, envs[1], policy, seed=42, delay=4)
        # Labelling runs in a second sim: the episode is the one `sparc eval --queue` plays.
        plain = run_queued_episode(render, policy, 42, render.horizon, delay=4)
        assert (r.success, len(r.state)) == (plain.success, plain.inferences)
        assert r.actions.shape == (len(r.state), policy.chunk_size, 7) and not r.delays.any()
        render.reset(42)
        expert = Expert("lift", 42)
        expert.resume(render)
        np.testing.assert_allclose(r.actions[0, 0], expert.act(render), atol=1e-5)
        # Later observations are of states the delayed robot reached, labelled from there.
        assert not np.allclose(r.state[1], r.state[0])
        assert np.abs(r.actions[1:, :, :3]).sum() > 0
    finally:
        render.close()


def _expert_episode(env, task: str, seed: int, max_steps: int):
    """The expert's own episode from ``seed``: its phase and action before each step."""
    env.reset(seed)
    driver = Expert(task, seed)
    driver.reset(env)
    while driver.phase != "done" and env.steps < max_steps:
        action = driver.act(env)
        yield driver.phase, action
        env.step(action)


def test_a_resumed_expert_goes_on_where_the_stack_expert_is():
    # The same seed plans the same hover heights and offsets: resumed at any step of the
    # expert's own episode, it should be in the phase the expert is in, and act alike.
    env = make_env("stack", image_size=64, seed=0, render=False)
    try:
        seen, closing = [], []
        for phase, _ in _expert_episode(env, "stack", 1000, 200):
            resumed = Expert("stack", 1000)
            resumed.resume(env)
            seen.append((phase, resumed.phase, resumed.act(env)))
            closing.append((resumed.phase, env.finger_closing_speed()))
        for phase in ("descend", "lift", "over", "lower"):
            at = [(r, a) for p, r, a in seen if p == phase]
            assert at, phase
            agree = np.mean([r == phase for r, _ in at])
            # The last steps of "lift" hold the cube high enough to carry it over: resumed
            # there it goes over at once (the expert's own run went higher first).
            assert agree >= (0.6 if phase == "lift" else 0.8), (
                phase, [r for r, _ in at if r != phase])
        # Fingers still closing on the cube finish the grasp: none of those labels lifts.
        speeds = [v for r, v in closing if r == "grasp"]
        assert max(speeds) > Expert.CLOSING_SPEED
        assert all(v <= Expert.CLOSING_SPEED for r, v in closing if r == "lift")
        held = [a for p, _, a in seen if p in ("lift", "over", "lower")]
        # Held, the hand stays closed and keeps its yaw (no 90-degree turn with the cube).
        assert all(a[6] > 0 for a in held)
        assert max(float(np.abs(a[3:6]).max()) for a in held) < 0.2
    finally:
        env.close()


def test_a_resumed_expert_lowers_the_can_the_pickplacecan_expert_lowers():
    env = make_env("pickplacecan", image_size=64, seed=0, render=False)
    try:
        lowering = []
        for phase, _ in _expert_episode(env, "pickplacecan", 1000, 300):
            if phase == "lower":
                # Other seeds draw other goals (+-1.5 cm) and heights, as `sparc dagger`'s
                # experts do: over the goal bin they lower all the same.
                for seed in (1000, 1001, 1002, 1003):
                    resumed = Expert("pickplacecan", seed)
                    resumed.resume(env)
                    lowering.append((seed, resumed.phase, resumed.act(env)[2]))
        assert len(lowering) > 20 and env.success()
        assert np.mean([p == "lower" for s, p, _ in lowering if s == 1000]) >= 0.8, lowering
        # Held over the goal bin, the label goes down to the bin floor, never up.
        assert all(dz < 0 for s, p, dz in lowering if p == "lower" and s == 1000), lowering
        assert max(dz for _, _, dz in lowering) < 0.2, lowering
    finally:
        env.close()


def test_a_hand_closed_on_nothing_reaches_for_the_cube_again(envs):
    env, _ = envs
    env.reset(1000)
    close = np.zeros(7)
    close[6] = 1.0
    for _ in range(15):
        env.step(close)
    resumed = Expert("lift", 1000)
    resumed.resume(env)
    assert resumed.phase in ("rise", "approach") and resumed.act(env)[6] < 0


def test_dagger_schedule_takes_chosen_seeds_and_cycles_the_delays():
    from sim_client.dagger import DaggerConfig

    assert DaggerConfig(episodes=3, seed_base=5000, delays=[2, 6]).schedule() == [
        (5000, 2), (5001, 6), (5002, 2)]
    # --seeds replaces the run of seeds; the delays go by position, not by seed - base
    assert DaggerConfig(seeds=[9013, 9002, 9040], delays=[2, 6]).schedule() == [
        (9013, 2), (9002, 6), (9040, 2)]
    with pytest.raises(ConfigError, match="repeats"):
        DaggerConfig(seeds=[9013, 9013]).validate()
