"""`sparc sim` against a scripted responder over real Zenoh on 127.0.0.1 (the sim is real)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from sparc_stream import keys, session, wire
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import SimConfig
from sparc_stream.session import ZenohConfig, open_session
from sparc_stream.telemetry import Metrics

ROBOT = "robot0"
SIZE = 32


PEER_CONFIG = pathlib.Path(__file__).parents[2] / "deploy" / "zenoh" / "peer.json5"


def local(**kw) -> ZenohConfig:
    # The shipped peer config: its deeper transmit queues keep a loaded CPU from dropping
    # one camera's raw frame out of a burst of three (Zenoh's default waits 1 ms).
    return ZenohConfig(mode="peer", multicast_scouting=False, gossip_scouting=False,
                       scouting_delay_ms=0, zenoh_config=PEER_CONFIG, **kw)


class RecordingEnv:
    """The real env, with every executed action kept (a stub at the edge, not a fake sim)."""

    def __init__(self, env):
        self._env = env
        self.actions: list[np.ndarray] = []

    def step(self, action):
        self.actions.append(np.array(action, np.float32))
        return self._env.step(action)

    def __getattr__(self, name):
        return getattr(self._env, name)


class Responder:
    """A scripted server: answers each complete observation (obs + every raw frame) with a
    chunk whose row i is ``[i / 100, 0, ..., 0, +1]``; ignores the first ``ignore`` ones and
    tells the robot it dropped the first ``drop`` after those (each notice preceded by one
    for an observation the robot never sent, which it must ignore)."""

    def __init__(self, zs, chunk: int, ignore: int = 0, max_committed: int = 0, drop: int = 0,
                 close_from: int = 0):
        self.chunk, self.ignore, self.max_committed = chunk, ignore, max_committed
        self.drop = drop
        self.close_from = close_from  # answers before this one keep the gripper open (-1)
        self.answers = 0
        self.arrived: dict[int, float] = {}  # obs seq -> perf_counter when complete here
        self.metrics = Metrics("responder")
        self.obs: list[wire.Obs] = []
        self.raw: dict[int, dict[str, wire.RawFrame]] = {}
        self._answered: set[int] = set()
        self._lock = threading.Lock()
        self._pub = session.MessagePublisher(zs, keys.actions(ROBOT), self.metrics)
        self._subs = [session.subscribe(zs, keys.obs(ROBOT), self._on, self.metrics),
                      session.subscribe(zs, keys.all_raw(ROBOT), self._on, self.metrics)]
        self._tokens = [session.declare_alive(zs, ROBOT, r) for r in ("edge", "server")]

    def _on(self, msg, key) -> None:
        with self._lock:
            if isinstance(msg, wire.RawFrame):
                self.raw.setdefault(msg.seq, {})[msg.camera] = msg
            else:
                self.obs.append(msg)
            done = [o for o in self.obs if len(self.raw.get(o.seq, {})) == len(o.cameras)
                    and o.seq not in self._answered]
            self._answered.update(o.seq for o in done)
            self.arrived.update((o.seq, time.perf_counter()) for o in done)
            skip = {o.seq for o in done[:self.ignore]}
            self.ignore = max(0, self.ignore - len(done))
            dropped = {o.seq for o in done if o.seq not in skip}
            dropped = set(sorted(dropped)[:self.drop])
            self.drop -= len(dropped)
        for o in done:
            if o.seq in skip:
                continue
            if o.seq in dropped:
                for seq in (1, o.seq):  # 1: never sent (seqs start at the clock in µs)
                    self._pub.put(wire.ObsDropped(robot=ROBOT, obs_seq=seq,
                                                  reason="frames_overdue", server_id="scripted"))
                continue
            actions = np.zeros((self.chunk, 7), np.float32)
            actions[:, 0] = np.arange(self.chunk) / 100
            actions[:, 1] = 0.5
            actions[:, -1] = 1.0 if self.answers >= self.close_from else -1.0
            self.answers += 1
            self._pub.put(wire.Actions(robot=ROBOT, obs_seq=o.seq, actions=actions,
                                       timings={"policy_ms": 1.0}, server_id="scripted",
                                       max_committed=self.max_committed))

    def close(self) -> None:
        for t in self._tokens:
            t.undeclare()
        for s in self._subs:
            s.undeclare()
        self._pub.close()


@pytest.fixture(scope="module")
def env():
    from sim_client.envs import make_env

    e = make_env("lift", image_size=SIZE, seed=0)
    yield e
    e.close()


def run_sim(env, tmp_path, chunk=None, ignore=0, max_committed=0, drop=0, close_from=0,
            **overrides):
    from sim_client.daemon import main

    ep = session.loopback()
    cfg = SimConfig(image_height=SIZE, image_width=SIZE, seeds=(0,),
                    results_json=str(tmp_path / "sim.json"), startup_timeout_s=10.0,
                    zenoh=local(connect=(ep,)), **overrides)
    rec = RecordingEnv(env)
    with open_session(local(listen=(ep,))) as zs:
        responder = (Responder(zs, chunk, ignore, max_committed, drop, close_from)
                     if chunk else None)
        try:
            rc = main(cfg, env=rec)
        finally:
            if responder is not None:
                responder.close()
    report = json.loads((tmp_path / "sim.json").read_text())
    return rc, report, rec.actions, responder


@pytest.mark.sim
def test_lockstep_executes_the_first_half_of_each_chunk_and_republishes_on_timeout(env,
                                                                                    tmp_path):
    rc, report, executed, responder = run_sim(
        env, tmp_path, chunk=4, ignore=1, run_mode="lockstep", horizon=6,
        lockstep_timeout_s=1.5, rerun=str(tmp_path / "sim.rrd"))
    assert rc == 0
    (ep,) = report["episodes"]
    assert ep["steps"] == 6 and ep["stalls"] == 0
    assert ep["timeouts"] == 1  # the ignored first observation was published again
    assert ep["observations"] == 4 and ep["chunks"] == 3
    # receding horizon: rows 0 and 1 of every chunk, in order (threshold 0.5 of 4)
    assert [round(float(a[0]) * 100) for a in executed] == [0, 1] * 3
    assert all(a[-1] == 1.0 for a in executed)
    # what went on the wire: per observation one raw frame per camera, same seq as the obs
    assert len(responder.obs) == 4 and len({o.seq for o in responder.obs}) == 4
    for o in responder.obs:
        frames = responder.raw[o.seq]
        assert set(frames) == set(o.cameras) == set(SimConfig().cameras)
        assert all(f.image.shape == (SIZE, SIZE, 3) for f in frames.values())
        assert o.state.shape == (9,) and o.instruction and o.task == "lift"
    assert [r["step"] for r in report["observations"]] == [0, 2, 4]
    assert all(r["server"] == {"policy_ms": 1.0} for r in report["observations"])
    assert report["telemetry"]["counters"]["lockstep_timeouts"] == 1
    assert (tmp_path / "sim.rrd").stat().st_size > 4 * SIZE * SIZE * 3  # frames were recorded


def reobserve_after(responder: Responder) -> float:
    """Seconds from the dropped observation reaching the responder to the next one."""
    first, second = sorted(responder.arrived)[:2]
    return responder.arrived[second] - responder.arrived[first]


@pytest.mark.sim
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_drop_notice_makes_the_robot_observe_again_at_once(env, tmp_path, mode):
    """The server says it gave up on the observation in flight: the robot observes again
    at once, far inside its timeout (10 s here), and counts it; the notice for an
    observation it never sent is ignored."""
    rc, report, _, responder = run_sim(
        env, tmp_path, chunk=8, drop=1, run_mode=mode, horizon=12, control_freq=20.0,
        lockstep_timeout_s=10.0, obs_timeout_s=10.0)
    assert rc == 0
    (ep,) = report["episodes"]
    assert ep["steps"] == 12 and ep["timeouts"] == 0 and ep["server_drops"] == 1
    assert ep["observations"] == ep["chunks"] + 1
    counters = report["telemetry"]["counters"]
    assert counters["obs_dropped_by_server.frames_overdue"] == 1
    assert counters["obs_dropped_ignored"] == 1
    wait = reobserve_after(responder)
    print(f"\n{mode}: next observation {wait * 1e3:.0f} ms after the dropped one")
    assert wait < 1.0, wait  # a render and a publish; waiting out the timeout would be 10 s
    assert ep["wall_s"] < 8.0


@pytest.mark.sim
def test_realtime_without_a_server_stalls_holding_its_pose(env, tmp_path):
    rc, report, executed, _ = run_sim(env, tmp_path, wait_for=(), horizon=10,
                                      control_freq=50.0, obs_timeout_s=0.05)
    assert rc == 0
    (ep,) = report["episodes"]
    assert ep["steps"] == 10 and ep["stalls"] == 10 and ep["stalls_before_first_chunk"] == 10
    assert ep["chunks"] == 0 and ep["observations"] >= 2 and ep["timeouts"] >= 1
    assert report["telemetry"]["counters"]["stalls"] == 10
    hold = np.array([0, 0, 0, 0, 0, 0, -1], np.float32)  # arm still, gripper as it was
    assert all(np.array_equal(a, hold) for a in executed)


@pytest.mark.sim
def test_realtime_queue_drops_the_steps_a_late_chunk_missed(env, tmp_path):
    rc, report, executed, responder = run_sim(env, tmp_path, chunk=8, horizon=30, control_freq=20.0,
                                      aggregation="latest_only", obs_timeout_s=5.0,
                                      reanchor=False)  # rows as sent: their index shows
    assert rc == 0
    (ep,) = report["episodes"]
    assert ep["chunks"] >= 2 and ep["stalls"] < ep["steps"] == 30
    # every row for an action executed since the observation was dropped, no more, no less:
    # steps stood still (waiting for the first chunk at least) do not use up rows
    records = report["observations"]
    assert ep["dropped_actions"] == sum(r["executed_since"] for r in records)
    assert all(0 <= r["executed_since"] <= r["late_steps"] for r in records)
    assert ep["stalls_before_first_chunk"] >= 1 and records[0]["executed_since"] == 0
    played = [a for a in executed if a[1] == 0.5]  # the responder's mark
    assert len(played) == ep["steps"] - ep["stalls"]
    assert all(0 <= round(float(a[0]) * 100) < 8 for a in played)
    assert round(float(played[0][0]) * 100) == 0  # the first chunk from its first row


@pytest.mark.sim
def test_realtime_reanchors_a_chunk_for_the_actions_executed_since_its_observation(env,
                                                                                   tmp_path):
    """Every chunk is rows i / 100 (x) and 0.5 (y). A chunk answering an observation that n
    actions of the previous chunk have followed starts at its row n, shifted in x by its
    rows 0..n-1 less the n actions executed; y, equal in both, is not shifted."""
    rc, report, executed, _ = run_sim(env, tmp_path, chunk=8, horizon=40, control_freq=20.0,
                                      aggregation="latest_only", obs_timeout_s=5.0)
    assert rc == 0 and report["reanchor"] is True
    checked = 0
    for r in report["observations"]:
        n, arrived = r["executed_since"], r["step"] + r["late_steps"]  # its first step
        if not 0 < n < 8 or arrived >= len(executed):
            continue
        before = [float(a[0]) for a in executed[:arrived] if a[1] == 0.5][-n:]  # not stalls
        expected = n / 100 + (sum(range(n)) / 100 - sum(before))
        assert float(executed[arrived][0]) == pytest.approx(expected, abs=1e-6)
        assert executed[arrived][1] == 0.5
        checked += 1
    assert checked >= 2


@pytest.mark.sim
def test_realtime_plays_a_late_first_chunk_from_its_first_row(env, tmp_path):
    """200 ms late at 20 Hz: the robot stands still 4+ steps for its first chunk, which
    still starts at row 0 (the pose it observed), as `sparc eval --delay` replays it."""
    rc, report, executed, _ = run_sim(env, tmp_path, chunk=16, horizon=16, control_freq=20.0,
                                      extra_latency_ms=200.0, obs_timeout_s=5.0)
    assert rc == 0
    (ep,) = report["episodes"]
    assert ep["stalls_before_first_chunk"] >= 4
    played = [round(float(a[0]) * 100) for a in executed if a[1] == 0.5]
    assert played and played[:4] == list(range(min(4, len(played))))


@pytest.mark.sim
def test_realtime_sends_the_committed_prefix_the_server_can_take(env, tmp_path):
    """Each observation after the first carries the queued actions the robot executes
    before its answer can arrive: as many as the measured round trip (here with 100 ms of
    emulated extra latency) plus a margin, up to the server's max_committed."""
    rc, report, executed, responder = run_sim(
        env, tmp_path, chunk=16, max_committed=4, horizon=40, control_freq=20.0,
        extra_latency_ms=100.0, obs_timeout_s=5.0)
    assert rc == 0
    later = [o for o in responder.obs[1:] if o.seq in {r["seq"] for r in report["observations"]}]
    assert later and all(1 <= len(o.committed) <= 4 for o in later)
    assert all(np.all(o.committed[:, 1] == 0.5) for o in later)  # the responder's own rows
    # >= 100 ms measured = 2+ steps at 20 Hz, + 1 of margin: 3 or 4 (the cap), unless the
    # queue held fewer when the observation went out (a loaded machine runs late).
    assert max(len(o.committed) for o in later) >= 3
    assert [r["committed"] for r in report["observations"][1:]] == [len(o.committed)
                                                                   for o in later]
    rc, report, _, responder = run_sim(env, tmp_path, chunk=16, max_committed=4, horizon=20,
                                       control_freq=20.0, committed="off")
    assert rc == 0 and all(len(o.committed) == 0 for o in responder.obs)


@pytest.mark.sim
def test_bad_task_is_a_config_error():
    from sim_client.daemon import main

    with pytest.raises(ConfigError, match="task='lifted'"):
        main(SimConfig(task="lifted", zenoh=local()))


def test_sim_help_lists_every_option():
    import dataclasses

    out = subprocess.run([sys.executable, "-m", "sparc_stream.cli", "sim", "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    names = [f.name for f in dataclasses.fields(SimConfig) if f.name != "zenoh"]
    names += [f.name for f in dataclasses.fields(ZenohConfig)]
    for name in names:
        assert "--" + name.replace("_", "-") in out.stdout, name


@pytest.mark.sim
def test_realtime_keeps_several_observations_in_flight_on_a_slow_link(env, tmp_path):
    """400 ms of extra latency at 20 Hz is 8+ steps of a 12-action chunk: with one
    observation in flight the queue runs dry every round trip; with three, answers arrive
    every round trip / 3 steps and the robot stalls much less."""
    runs = {}
    for n in (1, 3):
        rc, report, _, _ = run_sim(env, tmp_path, chunk=12, horizon=60,
                                           control_freq=20.0, extra_latency_ms=400.0,
                                           obs_timeout_s=5.0, max_in_flight=n)
        assert rc == 0
        (ep,) = report["episodes"]
        runs[n] = ep, report["observations"]
    (one, one_obs), (three, three_obs) = runs[1], runs[3]
    assert three["chunks"] >= 2 * one["chunks"]
    assert three["stalls"] - three["stalls_before_first_chunk"] < (
        one["stalls"] - one["stalls_before_first_chunk"]) / 2

    def overlapping(records) -> int:  # observations sent before the previous one's answer
        return sum(b["step"] < a["step"] + a["late_steps"]
                   for a, b in zip(records, records[1:], strict=False))

    assert overlapping(one_obs) == 0 and overlapping(three_obs) >= 2
    # standing still for its first chunk the robot has nothing new to show: the second
    # observation waits until it has executed actions of it
    first, second = three_obs[0], three_obs[1]
    assert second["step"] >= first["step"] + first["late_steps"]


@pytest.mark.sim
def test_holding_for_the_answer_runs_locksteps_rows_on_the_wall_clock(env, tmp_path):
    """Each chunk gives the rows lockstep executes (8 of 16), from its first row: the
    robot observed standing still and held its pose until the answer came."""
    rc, report, executed, _ = run_sim(env, tmp_path, chunk=16, horizon=40, control_freq=20.0,
                                      extra_latency_ms=100.0, obs_timeout_s=5.0,
                                      hold_for_answer=True)
    assert rc == 0
    (ep,) = report["episodes"]
    records = report["observations"]
    assert len(records) >= 2 and all(r["executed_since"] == 0 for r in records)
    assert all(r["committed"] == 0 for r in records)  # nothing queued when it asks
    played = [round(float(a[0]) * 100) for a in executed if a[1] == 0.5]
    assert played[:16] == [*range(8), *range(8)]
    assert ep["stalls"] >= 2 * len(records)  # 100 ms: 2+ steps held per answer
    assert report["hold_for_answer"] is True
    with pytest.raises(ConfigError, match="max_in_flight"):
        SimConfig(hold_for_answer=True, max_in_flight=2).validate()


@pytest.mark.sim
def test_answers_planned_before_the_robot_stopped_to_look_are_dropped_and_counted(env,
                                                                                   tmp_path):
    """Two in flight: when the robot stops before closing, the other observation it sent
    while moving is still unanswered; its answer arrives while it looks, keeps nothing, and
    the episode counts it (``unlooked``) beside its looks."""
    rc, report, _, _ = run_sim(env, tmp_path, chunk=8, horizon=40, control_freq=20.0,
                               extra_latency_ms=200.0, obs_timeout_s=5.0, close_from=1,
                               max_in_flight=2, look_before_grip=True)
    assert rc == 0
    (ep,) = report["episodes"]
    records = report["observations"]
    dropped = [r for r in records if r["kept"] == 0 and r["executed_since"] > 0]
    assert ep["looks"] >= 1 and ep["unlooked"] >= 1
    assert ep["unlooked"] == len(dropped)
    assert all(r["kept"] > 0 for r in records if r["executed_since"] == 0)


@pytest.mark.sim
def test_realtime_looks_before_a_gripper_change_planned_from_an_older_pose(env, tmp_path):
    """The first chunk keeps the gripper open, every later one closes it. The second
    answers an observation the robot has moved on from: it stops before closing, observes
    its still pose, and closes on the answer to that (executed from its first row)."""
    for look in (False, True):
        rc, report, executed, _ = run_sim(env, tmp_path, chunk=8, horizon=40,
                                          control_freq=20.0, extra_latency_ms=100.0,
                                          obs_timeout_s=5.0, close_from=1,
                                          look_before_grip=look)
        assert rc == 0 and report["look_before_grip"] is look
        (ep,) = report["episodes"]
        records = report["observations"]
        closed = next(i for i, a in enumerate(executed) if a[-1] > 0)
        answered = [r for r in records if r["step"] + r["late_steps"] <= closed]
        if not look:
            assert ep["looks"] == 0 and answered[-1]["executed_since"] > 0
            continue
        assert ep["looks"] == 1
        assert answered[-1]["executed_since"] == 0  # the chunk it closed on: a still pose
        assert round(float(executed[closed][0]) * 100) == 0  # from its first row
        stopped = executed[answered[-1]["step"]: closed]  # held while its answer came
        assert len(stopped) >= 2 and all(a[1] == 0 and a[-1] < 0 for a in stopped)
