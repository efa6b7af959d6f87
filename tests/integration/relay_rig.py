"""The edge/server rig of ``stream_fixtures`` with a ``sparc_stream.relay.Relay`` between them.

Topology: the robot listens, the edge listens and connects to the robot (the
edge side); the relay's edge-side session connects to both; the server connects
only to the relay's server-side endpoint. A :class:`Tap` on each side records
what was sent and what arrived, so faults are seen from outside the relay.
"""

from __future__ import annotations

import statistics
import threading
import time

import numpy as np
from stream_fixtures import (
    CAMERAS,
    ROBOT,
    Daemon,
    Endpoints,
    Robot,
    edge_heard_server,
    local,
    tiny_policy,
    wait_for,
)

from codec.registry import make_decoder, make_encoder
from edge.daemon import main as edge_main
from server.daemon import main as server_main
from sparc_stream import keys, session
from sparc_stream.faults import FaultConfig
from sparc_stream.relay import Relay
from sparc_stream.telemetry import Metrics


class RelayedEndpoints(Endpoints):
    def __init__(self) -> None:
        super().__init__()
        self.relay_server = session.loopback()

    def server_config(self, codec: str = "jpeg", **kw):
        cfg = super().server_config(codec, **kw)
        cfg.zenoh = local(connect=(self.relay_server,))
        return cfg

    def robot_config(self):
        return local(listen=(self.robot,))

    def relay(self, faults: FaultConfig | None = None, directions=("up", "down")) -> Relay:
        return Relay(local(connect=(self.robot, self.edge)), local(listen=(self.relay_server,)),
                     faults, robot=ROBOT, directions=directions)


class RelayedStream:
    """``with RelayedStream(codec) as rs:`` robot, edge, relay and server up, the edge heard
    from the server. ``restart_edge()`` and ``restart_relay()`` replace those mid-stream
    (the relay's network path going down and up); ``rcs`` holds every daemon's exit code
    once the block is left. ``rs.tap`` records the frames the edge sent."""

    def __init__(self, codec: str, faults: FaultConfig | None = None,
                 directions=("up", "down"), policy=None, endpoints=None) -> None:
        self.codec, self.faults, self.directions = codec, faults, directions
        self.policy = policy if policy is not None else tiny_policy()
        # Anything with the configs and a relay(faults, directions) context of its own.
        self.ep = endpoints if endpoints is not None else RelayedEndpoints()
        self.rcs: list[int | None] = []
        self.relay_counters: dict[str, int] = {}

    def __enter__(self) -> RelayedStream:
        # The network first: a router's clients cannot open their sessions without it.
        self.relay = self.ep.relay(self.faults, self.directions).__enter__()
        self._zs = session.open_session(self.ep.robot_config())
        self.robot, self.tap = Robot(self._zs), Tap(self._zs)
        self.edge = self.start_edge()
        self.server = Daemon(server_main, self.ep.server_config(self.codec), policy=self.policy)
        try:
            assert wait_for(lambda: self.robot.alive("edge") and self.robot.alive("server"),
                            timeout=60)
            assert wait_for(lambda: edge_heard_server(self.robot))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def start_edge(self):
        """An edge; anything with ``close() -> exit code`` (a subclass may run a process)."""
        return Daemon(edge_main, self.ep.edge_config(self.codec))

    def restart_edge(self) -> float:
        """Stop the edge and start a new one at once; seconds until the robot sees it."""
        t0 = time.perf_counter()
        self.rcs.append(self.edge.close())
        assert wait_for(lambda: not self.robot.alive("edge"), timeout=30)  # its token is gone
        self.edge = self.start_edge()
        assert wait_for(lambda: self.robot.alive("edge"), timeout=60)
        return time.perf_counter() - t0

    def restart_relay(self, down_s: float) -> None:
        """Close the relay (both its sessions: the path between the sides is gone), and
        open a new one on the same endpoints ``down_s`` later."""
        self._keep_counters()
        self.relay.__exit__(None, None, None)
        time.sleep(down_s)
        self.relay = self.ep.relay(self.faults, self.directions).__enter__()

    def _keep_counters(self) -> None:
        for k, v in self.relay.counters().items():
            self.relay_counters[k] = self.relay_counters.get(k, 0) + v

    def __exit__(self, *exc) -> None:
        self.rcs += [self.server.close(), self.edge.close()]
        self.tap.close()
        self.robot.close()
        self._keep_counters()
        self.relay.__exit__(None, None, None)
        self._zs.close()


class Tap:
    """Frames (per camera) and observation seqs on one side, in arrival order."""

    def __init__(self, zs) -> None:
        self.frames: dict[str, list] = {c: [] for c in CAMERAS}
        self.obs: list[int] = []
        self._lock = threading.Lock()
        m = Metrics("tap")
        self._subs = [session.subscribe(zs, keys.all_frames(ROBOT), self._on_frame, m),
                      session.subscribe(zs, keys.obs(ROBOT), self._on_obs, m)]

    def _on_frame(self, frame, key) -> None:
        with self._lock:
            self.frames[key.camera].append(frame)

    def _on_obs(self, obs, key) -> None:
        with self._lock:
            self.obs.append(obs.seq)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def disturbed(sent: list[int], arrived: list[int]) -> set[int]:
    """Seqs that never arrived, or arrived out of order (after a later one or before an
    earlier one), or more than once."""
    out = set(sent) - set(arrived)
    out |= {s for s in arrived if arrived.count(s) > 1}
    high = -1
    for s in arrived:
        if s < high:
            out.add(s)
            out |= {x for x in arrived if s < x <= high}
        high = max(high, s)
    return out


def faulted_observations(seqs: range, edge_tap: Tap, server_tap: Tap) -> set[int]:
    """Observations whose obs message or a frame of which the link lost or reordered, or
    that the edge never encoded (its own drops)."""
    bad = disturbed(list(seqs), server_tap.obs)
    for cam in CAMERAS:
        sent = [f.obs_seq for f in edge_tap.frames[cam]]
        bad |= set(seqs) - set(sent)
        bad |= disturbed(sent, [f.obs_seq for f in server_tap.frames[cam]])
    return bad


def recoveries(seqs: range, answered: set[int], faulted: set[int],
               bound: int) -> tuple[list[int], list]:
    """Observations from the last fault of each unanswered run to the first answer after it.

    A run of unanswered observations a..b ends at the answered b + 1; its recovery
    is b + 1 - f for the last faulted observation f in a - 1..b. Runs with no fault
    in them, or never answered again, come back as the second list, except a run at
    the very end whose last fault is under ``bound`` observations before the end.
    """
    out, unexplained, run = [], [], []
    for s in seqs:
        if s not in answered:
            run.append(s)
            continue
        if run:
            f = [x for x in range(run[0] - 1, run[-1] + 1) if x in faulted]
            (out.append(s - max(f)) if f else unexplained.append(tuple(run)))
            run = []
    if run:
        f = [x for x in range(run[0] - 1, run[-1] + 1) if x in faulted]
        if not f or seqs[-1] - max(f) >= bound:
            unexplained.append(("never answered again", *run))
    return out, unexplained


def summary(values: list[int]) -> dict[str, float]:
    return {"n": len(values), "max": max(values, default=0),
            "median": statistics.median(values) if values else 0}


def truth(codec: str, edge_tap: Tap, image_of, state_of,
          tap_may_miss: bool = False) -> dict[tuple[int, str], np.ndarray]:
    """(obs seq, camera) -> the image that frame must decode to.

    Learned codecs: the model's own reconstruction (``SPARC.reconstruct``) with the
    encoder's memory, replayed over the frames the edge sent; its coding-state
    checksum must be the one the edge put in each frame. Classical codecs: an
    independent decoder fed every frame the edge sent, in order.

    A tap beside the edge sees every frame it sent, and a gap in a camera's stream
    numbers is an error. A tap that reaches the edge through a router (``tap_may_miss``)
    misses what the router was forwarding when it closed: after a gap the coding state
    is unknown, and so is every frame up to the next refresh frame, left out here.
    """
    out = {}
    for cam in CAMERAS:
        sent, last, lost = edge_tap.frames[cam], None, False
        if codec in ("sparc", "hyperprior"):
            enc = make_encoder(codec, camera=cam)  # for its model, memory and camera index
            model, memory, idx = enc.model, enc.memory, enc.camera
        else:
            dec = make_decoder(codec)
        for f in sent:
            gap = last is not None and not f.refresh and f.seq != last + 1
            last = f.seq
            assert tap_may_miss or not gap, (cam, f.seq, "the tap missed a frame")
            lost = (lost or gap) and not f.refresh
            if lost:
                continue
            if codec in ("sparc", "hyperprior"):
                if f.refresh:
                    memory.clear()
                image, cs = model.reconstruct(image_of(cam, f.obs_seq), memory.tensor(),
                                              state_of(f.obs_seq), idx, None)
                assert cs.checksum == f.state_checksum, (cam, f.obs_seq)
                memory.push(cs.u)
                out[(f.obs_seq, cam)] = image
            else:
                out[(f.obs_seq, cam)] = dec.decode(f, state_of(f.obs_seq))
    return out


def stream(robot, seqs: range, period_s: float, step_of) -> None:
    """Publish observations at a fixed rate, answered or not (the realtime robot's way)."""
    due = time.perf_counter()
    for seq in seqs:
        robot.publish(seq, step_of(seq))
        due += period_s
        time.sleep(max(0.0, due - time.perf_counter()))
