"""Scripted experts: end-effector waypoints computed from live object poses.

Each expert is a list of phases (move above, descend, close, lift, ...). A phase
targets a gripper-site position recomputed every step from the sim, so a cube
that slides is followed, and ends when the site is within tolerance (or after a
fixed number of steps for the gripper phases). Per-episode noise from a seeded
generator (hover heights, grasp offsets, speeds, action jitter) gives the demos
their diversity; the same seed always replays the same episode.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sim_client.envs import SimEnv, SimError
from sparc_stream.types import ACTION_DIM, Observation

log = logging.getLogger(__name__)

# OSC_POSE maps an action of 1 to these deltas per control step (default_panda.json).
POS_SCALE = 0.05  # m
ORI_SCALE = 0.5  # rad
OPEN, CLOSED = -1.0, 1.0

Target = Callable[[SimEnv], np.ndarray]


@dataclass
class Phase:
    name: str
    target: Target  # gripper-site position to reach, recomputed every step
    grip: float  # OPEN or CLOSED
    tol: float = 0.01  # m: the phase ends once the site is this close ...
    steps: int = 0  # ... or, when > 0, after exactly this many steps (gripper phases)
    speed: float = 1.0  # cap on the position action's norm
    max_steps: int = 80  # give up on the phase (the episode then likely fails)
    holding: str | None = None  # body that must stay in the hand, else the expert re-plans
    # Resumed (Expert.resume): start at the last phase of its part of the task (reaching
    # for the object, or holding it) whose test passes (None: not a place to start, but
    # for the first phase of each part).
    resume_if: Callable[[SimEnv], bool] | None = None


def down_rotation(yaw: float) -> np.ndarray:
    """Gripper pointing straight down, its x axis at ``yaw`` about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def yaw_of(rot: np.ndarray) -> float:
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def rotvec(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (log map)."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if np.pi - angle < 1e-3:  # near pi the antisymmetric part vanishes; use the diagonal
        axis = np.sqrt(np.maximum((np.diag(rot) + 1.0) / 2.0, 0.0))
        return axis / np.linalg.norm(axis) * angle
    return axis / (2.0 * np.sin(angle)) * angle


def grasp_yaw(gripper_yaw: float, object_rot: np.ndarray, symmetry: float,
              avoid: np.ndarray | None = None) -> float:
    """The gripper yaw nearest to its current one that lines the fingers up with an
    object symmetric under rotations by ``symmetry`` (pi/2 for a cube).

    With ``avoid`` (a horizontal direction to a neighbouring object), the fingers,
    which close along the gripper's x axis, are turned across that direction
    instead, so that the outer finger does not land on the neighbour."""
    delta = yaw_of(object_rot) - gripper_yaw
    delta = (delta + symmetry / 2) % symmetry - symmetry / 2
    yaw = gripper_yaw + delta
    if avoid is None or symmetry > np.pi / 2 + 1e-6:
        return yaw
    side = np.arctan2(avoid[1], avoid[0])
    other = yaw - np.sign(delta or 1.0) * np.pi / 2  # the 90-degree alternative, turning back
    across = [abs(np.sin(y - side)) for y in (yaw, other)]
    return yaw if across[0] >= across[1] - 0.2 else other


class Expert:
    """Runs a task's phases; ``act(env)`` returns the next 7-D action.

    Position and orientation are steered by proportional control: at ``gain`` 1 an
    action asks for the whole remaining error in one control step (deadbeat), which
    converges in a few steps on a robot that acts at once and oscillates on one that
    acts on state several steps old (a real-time robot behind a network). ``gain``
    scales both loops (the per-episode speed noise stays) for slower, delay-tolerant
    demonstrations; the seeds' episodes are otherwise the same."""

    def __init__(self, task: str, seed: int, gain: float = 1.0):
        if not gain > 0:
            raise SimError(f"expert gain {gain} must be positive")
        self.gain_scale = gain
        if task not in _PLANNERS:
            raise SimError(f"no expert for task {task!r}; known: {sorted(_PLANNERS)}")
        self.task = task
        self.rng = np.random.default_rng(seed)
        self.phases: list[Phase] = []
        self.index = 0
        self.phase_steps = 0
        self.yaw = 0.0
        self.gain = 1.0
        self.jitter = 0.0
        self.replans = 0

    @property
    def done(self) -> bool:
        return self.index >= len(self.phases)

    @property
    def phase(self) -> str:
        return self.phases[self.index].name if not self.done else "done"

    def reset(self, env: SimEnv) -> None:
        """Plan the episode that starts at the env's current (just reset) state."""
        self.phases, self.yaw = _PLANNERS[self.task](env, self.rng)
        self.index = 0
        self.phase_steps = 0
        self.replans = 0
        self.gain = float(self.rng.uniform(0.8, 1.2)) * self.gain_scale
        self.jitter = float(self.rng.uniform(0.0, 0.06))

    GRASP_DISTANCE = 0.01  # m from the grasp point: close there ("descend" ends at 0.008)
    CLOSED_GAP = 0.055  # m between the fingers: closed on the object (open: ~0.08)
    EMPTY_GAP = 0.01  # m: closed on nothing (~0.002; on a cube 0.04, on the can 0.05)
    # Fingers still closing faster than this (m/s; ~0.1 while closing, under 0.03 once
    # on the cube) finish the grasp, in about SETTLE_STEPS steps from CLOSED_GAP, before
    # lifting: the expert's own grasp lifts only once they have stopped.
    CLOSING_SPEED = 0.04
    SETTLE_STEPS = 3

    def resume(self, env: SimEnv) -> None:
        """Plan from the env's current state in the middle of a task (someone else drove
        it here): as :meth:`reset`, but with the open hand at the grasp point start at
        the grasp, with it held (closed on it, within :attr:`DROP_DISTANCE`) at the last
        holding phase whose ``resume_if`` passes, keeping the hand's yaw, and else at the
        last phase before the grasp whose ``resume_if`` passes (an open hand already
        over the object goes on down, where a plan from scratch rises first).

        Held is the expert's own test of a grasp (:meth:`_dropped`). With the earlier test,
        the object's centre within 2 cm of the gripper site, a cube the real-time robot
        had grasped off-centre and carried counted as not held, and the label was to open
        the hand and approach again: 19 of 36 observations of three successful Stack
        rollouts at a 6-step delay, in `sparc dagger --robot queue`. Re-planned from the
        first carrying phase, a cube held over the other one went back up; re-planned
        yaw, the hand could turn 90 degrees with the cube in it. Fingers past
        :attr:`CLOSED_GAP` but still closing count as grasping, not held: with them held,
        resumed along the expert's own Stack episode the labels lifted 2 to 3 steps before
        the fingers had settled on the cube."""
        self.reset(env)
        carrying = next((i for i, p in enumerate(self.phases) if p.holding), None)
        if carrying is None or carrying == 0:
            return

        def last_passing(phases: range) -> int:
            return max(i for i in phases if i == phases[0] or (
                self.phases[i].resume_if is not None and self.phases[i].resume_if(env)))

        body = self.phases[carrying].holding
        site, rot = env.eef_pose()
        distance = float(np.linalg.norm(_body(env, body) - site))
        gap = _finger_gap(env)
        closed_on_it = self.EMPTY_GAP < gap < self.CLOSED_GAP and distance < self.DROP_DISTANCE
        if closed_on_it and env.finger_closing_speed() > self.CLOSING_SPEED:
            self.index = carrying - 1
            self.phase_steps = max(0, self.phases[self.index].steps - self.SETTLE_STEPS)
        elif closed_on_it:
            held = next((i for i in range(carrying, len(self.phases))
                         if not self.phases[i].holding), len(self.phases))
            self.index = last_passing(range(carrying, held))
            self.yaw = yaw_of(rot)
        elif gap >= self.CLOSED_GAP and float(np.linalg.norm(
                self.phases[carrying - 1].target(env) - site)) < self.GRASP_DISTANCE:
            self.index = carrying - 1
        else:
            self.index = last_passing(range(0, carrying))

    def act(self, env: SimEnv) -> np.ndarray:
        if not self.phases:
            self.reset(env)
        pos, rot = env.eef_pose()
        self._advance(env, pos)
        if self.done:  # hold still with the last gripper command
            action = np.zeros(ACTION_DIM)
            action[6] = self.phases[-1].grip
            return action
        phase = self.phases[self.index]
        if phase.holding and self._dropped(env, pos, phase.holding):
            return self._replan(env, pos)
        self.phase_steps += 1
        move = (phase.target(env) - pos) / POS_SCALE * self.gain
        norm = np.linalg.norm(move)
        if norm > phase.speed:
            move *= phase.speed / norm
        move = move + self.rng.normal(0.0, self.jitter, 3)
        turn = rotvec(down_rotation(self.yaw) @ rot.T) / ORI_SCALE * self.gain_scale
        return np.concatenate([np.clip(move, -1, 1), np.clip(turn, -1, 1), [phase.grip]])

    MAX_REPLANS = 3
    DROP_DISTANCE = 0.05  # m between gripper site and a body it should be holding

    def _dropped(self, env: SimEnv, pos: np.ndarray, body: str) -> bool:
        return bool(np.linalg.norm(_body(env, body) - pos) > self.DROP_DISTANCE)

    def _replan(self, env: SimEnv, pos: np.ndarray) -> np.ndarray:
        """The object slipped or the grasp missed: plan the task again from here."""
        if self.replans >= self.MAX_REPLANS:
            self.index = len(self.phases)
            return self.act(env)
        log.debug("%s: lost the object in phase %s, re-planning", self.task, self.phase)
        self.replans += 1
        self.phases, self.yaw = _PLANNERS[self.task](env, self.rng)
        self.index = 0
        self.phase_steps = 0
        return self.act(env)

    def _advance(self, env: SimEnv, pos: np.ndarray) -> None:
        while not self.done:
            phase = self.phases[self.index]
            if phase.steps > 0:
                finished = self.phase_steps >= phase.steps
            else:
                near = np.linalg.norm(phase.target(env) - pos) < phase.tol
                finished = near or self.phase_steps >= phase.max_steps
                if not near and finished:
                    log.debug("%s: phase %s timed out", self.task, phase.name)
            if not finished:
                return
            self.index += 1
            self.phase_steps = 0


def _body(env: SimEnv, name: str) -> np.ndarray:
    return env.body_pose(name)[0]


def _finger_gap(env: SimEnv) -> float:
    """Metres between the two finger joints (open ~0.08, on a cube 0.04, on nothing ~0)."""
    qpos = env.state()[7:9]
    return float(qpos[0] - qpos[1])


def _pick(env: SimEnv, rng: np.random.Generator, body: str, symmetry: float | None,
          grasp_dz: float, avoid: str | None = None) -> tuple[list[Phase], float]:
    """Phases that bring the open gripper above ``body``, down around it, and closed."""
    pos, rot = env.eef_pose()
    yaw = yaw_of(rot)
    if symmetry is not None:
        toward = None if avoid is None else (_body(env, avoid) - _body(env, body))[:2]
        yaw = grasp_yaw(yaw, env.body_pose(body)[1], symmetry, avoid=toward)
    offset = np.array([*rng.normal(0.0, 0.003, 2), grasp_dz + rng.uniform(-0.006, 0.004)])
    hover = np.array([0.0, 0.0, rng.uniform(0.06, 0.12)])

    def over_it(e: SimEnv) -> bool:  # where "approach" ends, or lower, hand open
        # Within 2.5 cm across, descending corrects it on the way down: the open fingers
        # (8 cm apart) about clear a 4 cm cube; the expert's own run comes within 0.8 cm,
        # and the real-time robot closed 2.2 cm off on a cube it then stacked (a traced
        # `sparc dagger --robot queue` rollout, seed 5001, delay 5).
        site = e.eef_pose()[0]
        grasp_at = _body(e, body) + offset
        return bool(np.linalg.norm((site - grasp_at)[:2]) < 0.025
                    and site[2] < grasp_at[2] + hover[2] + 0.02
                    and _finger_gap(e) >= Expert.CLOSED_GAP)

    phases = []
    if pos[2] < _body(env, body)[2] + hover[2] - 0.02:
        # A re-plan after a miss starts low, beside the object: rise before moving over.
        phases.append(Phase("rise", _FromHere(np.zeros(3), z=_body(env, body)[2] + hover[2]),
                            OPEN, tol=0.02))
    return phases + [
        Phase("approach", lambda e: _body(e, body) + offset + hover, OPEN, tol=0.02),
        Phase("descend", lambda e: _body(e, body) + offset, OPEN, tol=0.008, speed=0.6,
              max_steps=40, resume_if=over_it),
        Phase("grasp", lambda e: _body(e, body) + offset, CLOSED, steps=int(rng.integers(8, 12))),
    ], yaw


def _carry_to(body: str, goal: Target) -> Target:
    """Site target that puts ``body`` (held) at ``goal``, whatever its offset in the hand."""
    def target(env: SimEnv) -> np.ndarray:
        site = env.eef_pose()[0]
        return goal(env) + (site - _body(env, body))
    return target


class _FromHere:
    """Site target fixed where the phase starts, moved by ``delta`` (or to height ``z``).

    A class, not a closure, so that ``copy.deepcopy`` of an expert copies where its
    phase started (`sparc corrections` branches copies of a running expert)."""

    def __init__(self, delta: np.ndarray, z: float | None = None):
        self.delta, self.z = delta, z
        self.start: np.ndarray | None = None

    def __call__(self, env: SimEnv) -> np.ndarray:
        if self.start is None:
            self.start = env.eef_pose()[0].copy()
        goal = self.start + self.delta
        if self.z is not None:
            goal[2] = self.z
        return goal


def _table_z(env: SimEnv) -> float:
    return float(env.env.model.mujoco_arena.table_offset[2])


def plan_lift(env: SimEnv, rng: np.random.Generator) -> tuple[list[Phase], float]:
    phases, yaw = _pick(env, rng, "cube_main", np.pi / 2, grasp_dz=0.0)
    up = _FromHere(np.zeros(3), z=_table_z(env) + rng.uniform(0.10, 0.16))
    phases.append(Phase("lift", up, CLOSED, tol=0.015, speed=0.8, holding="cube_main"))
    return phases, yaw


def plan_stack(env: SimEnv, rng: np.random.Generator) -> tuple[list[Phase], float]:
    phases, yaw = _pick(env, rng, "cubeA_main", np.pi / 2, grasp_dz=0.0, avoid="cubeB_main")
    # cubeA (half size 2 cm) goes onto cubeB (half size 2.5 cm): centres 4.5 cm apart.
    stacked = 0.045
    hover = rng.uniform(0.03, 0.06)
    drop = rng.uniform(0.004, 0.008)
    jitter = np.array([*rng.normal(0.0, 0.002, 2), 0.0])

    def above(h: float) -> Target:
        return lambda e: _body(e, "cubeB_main") + jitter + np.array([0.0, 0.0, stacked + h])

    up = _FromHere(np.zeros(3), z=_table_z(env) + 0.05 + stacked + hover + 0.02)

    def beside(e: SimEnv) -> float:  # horizontal distance of the held cube from its goal
        return float(np.linalg.norm((_body(e, "cubeA_main") - above(hover)(e))[:2]))

    def lifted(e: SimEnv) -> bool:  # high enough to carry the cube over the other one
        # ... or near it, clear of its top: "over" centres it, where a plan from "lift"
        # rose first (the hand 2-4 cm off the other cube, going down, was sent back up).
        cube = _body(e, "cubeA_main")[2]
        return bool(cube >= above(hover)(e)[2] - 0.01 or (
            beside(e) < 0.04 and cube >= _body(e, "cubeB_main")[2] + stacked - 0.005))

    def over_it(e: SimEnv) -> bool:  # above the other cube (or on it, a little off), low
        # Within 2 cm across, the cube (2 cm half size) rests on the other (2.5 cm): lower
        # and let go, where a plan from "lift" would raise it again.
        return bool(beside(e) < 0.02 and _body(e, "cubeA_main")[2] < above(hover)(e)[2] + 0.01)

    phases += [
        Phase("lift", up, CLOSED, tol=0.02, speed=0.8, holding="cubeA_main"),
        Phase("over", _carry_to("cubeA_main", above(hover)), CLOSED, tol=0.008, speed=0.8,
              holding="cubeA_main", resume_if=lifted),
        Phase("lower", _carry_to("cubeA_main", above(drop)), CLOSED, tol=0.004, speed=0.3,
              holding="cubeA_main", resume_if=over_it),
        Phase("release", _FromHere(np.zeros(3)), OPEN, steps=int(rng.integers(6, 10))),
        Phase("retreat", _FromHere(np.array([0.0, 0.0, 0.08])), OPEN, tol=0.02),
    ]
    return phases, yaw


def plan_pickplacecan(env: SimEnv, rng: np.random.Generator) -> tuple[list[Phase], float]:
    # A cylinder: any yaw grasps it, so the gripper keeps its own.
    phases, yaw = _pick(env, rng, "Can_main", None, grasp_dz=0.01)
    # The can's centre standing on a bin floor (where robosuite puts it at reset). Not
    # the can's height now: resumed with the can in the hand, "lower" then aimed at
    # where it was held, and the labels over the goal bin said rise and let go.
    can = env.env.objects[env.env.object_id]
    rest_z = float(env.env.bin2_pos[2] - can.bottom_offset[2])
    # robosuite's target is the middle of the can's compartment in the far bin, at the
    # edge of the Panda's reach (the arm tilts and crawls there); aim for the part of
    # the compartment nearest the robot, clear of the dividers.
    centre = np.array(env.env.target_bin_placements[env.env.object_id], dtype=float)
    quarter = np.array(env.env.bin_size[:2], dtype=float) / 4.0
    goal = centre.copy()
    goal[:2] = centre[:2] - quarter * np.array([0.45, 0.45]) + rng.uniform(-0.015, 0.015, 2)
    # The bin walls top out 0.1 m above the bins; carry the can's bottom clear of them.
    carry_z = float(env.env.bin2_pos[2]) + 0.1 + rng.uniform(0.10, 0.15)
    drop = rng.uniform(0.02, 0.04)
    near_goal = 0.035  # m across: over the goal, lower from here

    def over_goal(e: SimEnv) -> np.ndarray:
        return np.array([goal[0], goal[1], carry_z])

    def at_goal(e: SimEnv) -> np.ndarray:
        return np.array([goal[0], goal[1], rest_z + drop])

    def beside(e: SimEnv) -> float:  # horizontal distance of the held can from its goal
        return float(np.linalg.norm(_body(e, "Can_main")[:2] - goal[:2]))

    def lifted(e: SimEnv) -> bool:  # where "lift" ends (its tolerance) or near the goal
        return bool(e.eef_pose()[0][2] >= carry_z - 0.03 or beside(e) < near_goal)

    def over_it(e: SimEnv) -> bool:  # where "carry" ends: above the goal, not above carry_z
        # Within near_goal across, lower (the lower target centres it on the way): with
        # 2 cm, a can 2-3 cm off its goal (each expert draws its own, +-1.5 cm) on the
        # way down was labelled "carry", back up to carry_z, and the policy bounced.
        return bool(beside(e) < near_goal and _body(e, "Can_main")[2] < carry_z + 0.02)

    phases += [
        Phase("lift", _FromHere(np.zeros(3), z=carry_z), CLOSED, tol=0.03, speed=0.8,
              holding="Can_main"),
        Phase("carry", _carry_to("Can_main", over_goal), CLOSED, tol=0.02, holding="Can_main",
              resume_if=lifted),
        Phase("lower", _carry_to("Can_main", at_goal), CLOSED, tol=0.01, speed=0.5,
              holding="Can_main", resume_if=over_it),
        Phase("release", _FromHere(np.zeros(3)), OPEN, steps=int(rng.integers(6, 10))),
        Phase("retreat", _FromHere(np.array([0.0, 0.0, 0.10])), OPEN, tol=0.02),
    ]
    return phases, yaw


_PLANNERS: dict[str, Callable[[SimEnv, np.random.Generator], tuple[list[Phase], float]]] = {
    "lift": plan_lift,
    "stack": plan_stack,
    "pickplacecan": plan_pickplacecan,
}


@dataclass
class Episode:
    seed: int
    success: bool
    steps: int
    observations: list[Observation]  # one per action, taken before it (when recorded)
    actions: list[np.ndarray]
    rewards: list[float]
    states: list[np.ndarray]  # MuJoCo states before each action (when recorded)


def run_episode(env: SimEnv, expert: Expert, seed: int, record: bool = False,
                with_images: bool = True, settle: int = 3, delay: int = 0) -> Episode:
    """Reset to ``seed`` and let the expert act until success has held ``settle`` steps
    or the horizon runs out. With ``record`` the episode keeps what a demo needs.

    ``delay`` d: each action is computed from the state d steps before it is applied
    (the robot stands still, gripper open, for the first d steps), the feedback delay
    a real-time robot has; recording keeps the actions as applied."""
    if delay < 0:
        raise SimError(f"delay {delay} must be non-negative")
    env.reset(seed)
    expert.reset(env)
    ep = Episode(seed, False, 0, [], [], [], [])
    held = 0
    pending: collections.deque[np.ndarray] = collections.deque()
    while ep.steps < env.horizon and held < settle:
        if record:
            ep.observations.append(env.observe(with_images=with_images))
            ep.states.append(env.sim_state())
        pending.append(expert.act(env))
        action = pending.popleft() if len(pending) > delay else _still()
        reward = env.step(action)
        ep.steps += 1
        if record:
            ep.actions.append(action.astype(np.float32))
            ep.rewards.append(reward)
        held = held + 1 if env.success() else 0
    ep.success = held >= settle
    return ep


def _still() -> np.ndarray:
    """Hold position with the gripper open: the robot before its first action arrives."""
    action = np.zeros(ACTION_DIM)
    action[6] = OPEN
    return action
