"""Asynchronous action chunking: the robot-side queue of future actions.

The robot executes one action per control step from this queue and asks for a
new observation to be answered when the queue falls to ``chunk_size_threshold`` of
a chunk (LeRobot's async inference, SPARC's real-world setup: threshold 0.5).
Row ``k`` of a chunk is the action due after ``k`` more actions from the state
it observed. :meth:`add_answer` places a chunk by the actions the robot executed
since its observation: their rows are dropped, and where an action is already
queued for a step the two are aggregated. Steps the robot stalled through do not
count (holding its pose, it is still where the chunk starts), which is also how
`sparc eval --delay` replays a delay: the first chunk of an episode, waited for
standing still, is executed from row 0. With ``reanchor`` the rest of an arriving
chunk is first shifted by :func:`reanchor` for the actions executed since its
observation. With ``look_before_grip`` a gripper change is made only from a chunk
planned from the pose it starts at (answering an observation no action has followed):
before one planned from an older pose the queue empties and stalls (``looking``) until
the answer to an observation of the still pose arrives; answers to older ones are
dropped (``unlooked``).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable

import numpy as np

from sparc_stream.types import ACTION_DIM
from sparc_stream.wire import MAX_CHUNK

POSE_DIMS = ACTION_DIM - 1  # OSC_POSE position and rotation increments; the last is the gripper
GRIPPER_OPEN = -1.0  # robosuite's Panda gripper: -1 open, +1 closed

# old, new -> executed action (LeRobot's aggregate functions)
AGGREGATE: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "weighted_average": lambda old, new: 0.3 * old + 0.7 * new,
    "latest_only": lambda old, new: new,
    "average": lambda old, new: 0.5 * old + 0.5 * new,
    "conservative": lambda old, new: 0.7 * old + 0.3 * new,
}


def _chunk(actions) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float32)
    if actions.ndim != 2:
        raise ValueError(f"an action chunk is 2-D (steps, dims), got shape {actions.shape}")
    return actions


def reanchor(actions: np.ndarray, executed: np.ndarray) -> np.ndarray:
    """``actions``, a chunk answering an observation, for a robot that has executed
    ``executed`` (n, dims) since: rows from n on, shifted by the pose the plan's first n
    rows would have moved that the executed ones did not.

    OSC_POSE actions are pose increments, and a chunk row is planned as if every row
    before it had been executed. A policy learned from a deadbeat expert puts its
    correction of an error it sees into the first rows; a robot behind a delay executes
    the previous chunk's rows instead, whose plan thought that error already gone, so
    the correction is never made. Carrying the difference of the two sums (position and
    rotation, not the gripper) into the rows that are executed restores it. Each row stays
    in the [-1, 1] action range; what one row cannot take goes on to the next.

    Shipped policy, Stack, 30 seeds from 42, replayed delay of 4 control steps
    (`sparc eval --delay 4`): 2/30 without, 24/30 with, against 25/30 in lockstep
    (results/rtc/reanchor_stack_d4.json); in real time at this machine's own latency
    3/30 without, 23/30 with (results/realtime/stack_extra0_reanchor.json).
    """
    actions = np.array(actions, dtype=np.float32)
    n = len(executed)
    if n == 0 or n >= len(actions):
        return actions
    executed = np.asarray(executed, dtype=np.float32)
    offset = actions[:n, :POSE_DIMS].sum(0) - executed[:, :POSE_DIMS].sum(0)
    for row in actions[n:]:
        wanted = row[:POSE_DIMS] + offset
        row[:POSE_DIMS] = np.clip(wanted, -1.0, 1.0)
        offset = wanted - row[:POSE_DIMS]
    return actions


def stretch(actions: np.ndarray, factor: float) -> np.ndarray:
    """``actions``, a chunk planned one row per control step, executed ``factor`` times
    slower: round(len * factor) rows that move the same pose along the same path (the
    cumulative pose increments, interpolated linearly in time, differenced per control
    step), each row's gripper command that of the planned row it falls in.

    A robot whose answers arrive d control steps after their observation runs a feedback
    loop d steps late; slowed by ``factor`` the plan sees a delay of d / factor of its own
    steps. The scripted experts show the trade (results/experts_delay): at their deadbeat
    gain 0/20 Stack episodes survive a delay of 8 steps, at gain 0.3 all 20 do.
    """
    actions = np.asarray(actions, dtype=np.float32)
    if factor < 1.0:
        raise ValueError(f"a chunk is stretched by a factor >= 1, got {factor}")
    if factor == 1.0 or len(actions) == 0:
        return actions.copy()
    n = len(actions)
    m = max(1, round(n * factor))
    planned = np.arange(n + 1, dtype=np.float64)
    path = np.concatenate([np.zeros((1, POSE_DIMS)),
                           np.cumsum(actions[:, :POSE_DIMS], axis=0, dtype=np.float64)])
    at = np.arange(m + 1, dtype=np.float64) * (n / m)
    moved = np.stack([np.interp(at, planned, path[:, k]) for k in range(POSE_DIMS)], axis=1)
    out = np.empty((m, actions.shape[1]), np.float32)
    out[:, :POSE_DIMS] = np.diff(moved, axis=0)
    rows = np.minimum(((np.arange(m) + 0.5) * (n / m)).astype(int), n - 1)
    out[:, POSE_DIMS:] = actions[rows, POSE_DIMS:]
    return out


def hold(gripper: float) -> np.ndarray:
    """The action of a stall: the arm holds its pose, the gripper keeps its last command
    (a zero gripper action would half-open it and drop the cube)."""
    action = np.zeros(ACTION_DIM, np.float32)
    action[-1] = gripper
    return action


# More in flight load the host in proportion. Uncapped, a 2-core host running sim, edge
# and server at 400 ms extra latency fell behind, its round trips grew, and with them
# the observations asked for: Stack episodes took 31 s of wall clock for 12.5 s of
# control, with observations timing out (a stopped run, its log not kept). Capped, a
# longer round trip spaces the observations wider instead.
MAX_AUTO_IN_FLIGHT = 3


def in_flight_for(delay_steps: int, chunk_size: int) -> int:
    """The fewest observations in flight that keep the queue fed, up to
    :data:`MAX_AUTO_IN_FLIGHT`: a chunk answering an observation ``delay_steps`` old has
    chunk - delay rows left to play, so answers must come that often: one in flight up to
    half a chunk of delay, then more.

    Measured with the queue's step-clock replay (`sparc eval --queue`, shipped policy,
    raw frames, 30 seeds from 42, results/queue): PickPlaceCan 26/30 with one at 9 steps,
    28/30 with two; 15/30 with one at 12 steps, 20/30 with three."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    left = max(1, chunk_size - delay_steps)
    return min(MAX_AUTO_IN_FLIGHT, max(1, math.ceil(delay_steps / left)))


def may_send(in_flight: int, executed_since_newest: int, delay_steps: int,
             max_in_flight: int, looking: bool = False) -> bool:
    """Whether a robot that wants an observation answered may send one now: with none in
    flight, yes; with fewer than ``max_in_flight``, once it has executed a round trip
    (``delay_steps``) / max_in_flight actions since the newest, so answers arrive evenly.
    Stalled steps do not count: a robot standing still has nothing new to show. Spaced by
    control steps instead, the second observation went out while the robot still waited
    for its first chunk, and PickPlaceCan kept 15/30 at 200 ms extra latency with two in
    flight (results/realtime/pickplacecan_extra200_reanchor_inflight2.json).

    A robot ``looking`` (:attr:`ActionQueue.looking`: stopped before a gripper change) sends
    the observation of its still pose unless one taken there is in flight: the answers to
    those sent before it stopped are dropped, so the in-flight limit does not hold it back."""
    if in_flight == 0:
        return True
    if looking:
        return executed_since_newest > 0
    if in_flight >= max_in_flight:
        return False
    return executed_since_newest >= max(1, math.ceil(delay_steps / max_in_flight))


class ActionQueue:
    """Thread-safe: the receiver thread calls :meth:`add_chunk`, the control loop the rest."""

    def __init__(self, chunk_size: int, chunk_size_threshold: float = 0.5,
                 aggregation: str = "weighted_average", reanchor: bool = False,
                 look_before_grip: bool = False):
        if aggregation not in AGGREGATE:
            raise ValueError(f"aggregation {aggregation!r} is not one of {sorted(AGGREGATE)}")
        if not 0.0 <= chunk_size_threshold <= 1.0:
            raise ValueError(f"chunk_size_threshold must be in [0, 1], got {chunk_size_threshold}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        self.chunk_size = chunk_size
        self.threshold = chunk_size_threshold
        self._aggregate = AGGREGATE[aggregation]
        self._actions: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()
        self.reanchor = reanchor
        self.look_before_grip = look_before_grip
        self._fresh: set[int] = set()  # steps whose action was planned from the pose it starts at
        self.looking = False  # stopped before a gripper change, waiting for a fresh plan
        self.looks = 0  # times it stopped so
        self.unlooked = 0  # chunks dropped while looking: planned from an older pose
        # executed actions, newest last: as many as a chunk of the wire can outlast
        self._executed: deque[np.ndarray] = deque(maxlen=MAX_CHUNK)
        self.next_step = 0  # the step the robot executes next
        self.stalls = 0  # control steps with no action queued
        self.dropped = 0  # received actions for steps already executed
        self.stale_chunks = 0  # chunks with nothing left to execute

    def __len__(self) -> int:
        with self._lock:
            return sum(1 for s in self._actions if s >= self.next_step)

    def add_chunk(self, obs_step: int, actions: np.ndarray) -> int:
        """Queue a chunk answering the observation of step ``obs_step``; returns actions kept."""
        actions = _chunk(actions)
        with self._lock:
            return self._add(obs_step, actions)

    def add_answer(self, actions: np.ndarray, executed_since: int) -> int:
        """Queue a chunk whose observation was taken ``executed_since`` executed actions
        ago (stalled steps excluded); returns actions kept. Aligning by control steps
        instead skips the first rows of a chunk the robot stood still waiting for, and the
        plan never catches up: Lift 0/5 against 5/5 at 8 steps of delay (seeds 42-46)."""
        if executed_since < 0:
            raise ValueError(f"executed_since must be >= 0, got {executed_since}")
        actions = _chunk(actions)
        with self._lock:
            if self.looking:
                if executed_since > 0:
                    self.unlooked += 1
                    return 0
                self.looking = False
            if self.reanchor and 0 < executed_since < len(actions):
                if executed_since > len(self._executed):
                    raise ValueError(f"{executed_since} actions executed since the "
                                     f"observation, but the queue executed "
                                     f"{len(self._executed)} since its reset")
                actions = reanchor(actions, list(self._executed)[-executed_since:])
            return self._add(self.next_step - executed_since, actions, fresh=executed_since == 0)

    def _add(self, first_step: int, actions: np.ndarray, fresh: bool = False) -> int:
        kept = 0
        for i, action in enumerate(actions):
            step = first_step + i
            if step < self.next_step:
                self.dropped += 1
                continue
            old = self._actions.get(step)
            self._actions[step] = action if old is None else self._aggregate(old, action)
            (self._fresh.add if fresh else self._fresh.discard)(step)
            kept += 1
        if kept == 0:
            self.stale_chunks += 1
        return kept

    def pop(self) -> np.ndarray | None:
        """The action for the current step (None counts a stall); advances the step."""
        with self._lock:
            action = self._actions.pop(self.next_step, None)
            if action is not None and self._must_look(action):
                self._actions.clear()
                self._fresh.clear()
                self.looking = True
                self.looks += 1
                action = None
            self._fresh.discard(self.next_step)
            for s in [s for s in self._actions if s < self.next_step]:
                del self._actions[s]
            self.next_step += 1
            if action is None:
                self.stalls += 1
            else:
                self._executed.append(action)
            return action

    def _must_look(self, action: np.ndarray) -> bool:
        """With ``look_before_grip``: ``action`` changes the gripper (closes an open one,
        opens a closed one) and was planned from an observation older than the pose it
        would be executed at."""
        if not self.look_before_grip or self.next_step in self._fresh:
            return False
        gripper = self._executed[-1][-1] if self._executed else GRIPPER_OPEN
        return (float(action[-1]) > 0) != (float(gripper) > 0)

    def needs_observation(self, min_actions: int = 0) -> bool:
        """True when the queue has fallen to the threshold fraction of a chunk, or to
        ``min_actions`` (the measured round trip in steps plus a margin) if that is more:
        a slow host or link asks earlier instead of running the queue dry."""
        return len(self) <= max(self.threshold * self.chunk_size, min_actions)

    def peek(self, n: int) -> np.ndarray:
        """The next ``n`` queued actions from the current step on, stopping at the first
        step with none: what the robot is committed to execute. (k, dims), k <= n."""
        with self._lock:
            out = []
            for step in range(self.next_step, self.next_step + max(0, n)):
                if step not in self._actions:
                    break
                out.append(self._actions[step])
        if not out:
            return np.zeros((0, 0), np.float32)
        return np.stack(out).astype(np.float32)

    def reset(self) -> None:
        with self._lock:
            self._actions.clear()
            self._executed.clear()
            self._fresh.clear()
            self.looking = False
            self.next_step = 0
