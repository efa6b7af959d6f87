"""robosuite tasks behind one small interface: Panda, OSC pose at 20 Hz, three cameras.

Cameras are not robosuite observables here: the env is built with
``use_camera_obs=False`` and `SimEnv.observe` renders the three views from
``env.sim`` only when asked, so the steps in between (experts, the async
executor between observations) run at the no-camera speed (~70 steps/s).
"""

from __future__ import annotations

import logging
import os
import random
import xml.etree.ElementTree as ET
from dataclasses import dataclass

# MuJoCo picks its GL backend at import time; EGL renders headless, OSMesa is the fallback.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# robosuite's numba kernels cost a ~10 s JIT on first use and buy nothing measurable here.
os.environ.setdefault("NUMBA_DISABLE_JIT", "1")

import numpy as np  # noqa: E402
import robosuite  # noqa: E402
import robosuite.macros as macros  # noqa: E402

from sparc_stream.dataset import KNOWN_INSTRUCTIONS  # noqa: E402
from sparc_stream.types import ACTION_DIM, CAMERAS, STATE_KEYS, Observation  # noqa: E402

log = logging.getLogger(__name__)


class _KnownMissingParts(logging.Filter):
    """robosuite warns at every env build that its default composite controller names
    parts a Panda does not have (legs, head, torso, base, left arm): true, and noise in
    every progress bar."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "but the robot does not have this component" not in record.getMessage()


logging.getLogger("robosuite_logs").addFilter(_KnownMissingParts())

# robosuite's default ("opengl") convention returns images upside down.
macros.IMAGE_CONVENTION = "opencv"

CONTROL_FREQ = 20


@dataclass(frozen=True)
class TaskSpec:
    env_name: str  # robosuite environment class name
    instruction: str  # the one language instruction of the task
    horizon: int  # max control steps per episode (expert needs + margin)


def _spec(env_name: str, horizon: int) -> TaskSpec:
    # The instruction lives beside the dataset reader so that demos read without MuJoCo.
    return TaskSpec(env_name, KNOWN_INSTRUCTIONS[env_name][1], horizon)


TASKS: dict[str, TaskSpec] = {
    "lift": _spec("Lift", 150),
    "stack": _spec("Stack", 250),
    "pickplacecan": _spec("PickPlaceCan", 300),
}

# A side camera for arenas that lack one (the bins arena of PickPlace): looks at both
# bins from the robot's left, high enough that the near bin does not hide the far one.
_SIDE_CAMERA = {
    "name": "sideview",
    "mode": "fixed",
    "pos": "0.1 1.1 1.6",
    "quat": "0 0 0.4591 0.8884",  # looks at (0.1, 0, 0.82)
}


class SimError(RuntimeError):
    """The simulation was asked something it cannot do (unknown task, bad action...)."""


def fast_render_xml(xml: str) -> str:
    """Turn off shadows, MSAA and reflections: ~100x faster offscreen rendering at 128²."""
    root = ET.fromstring(xml)
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("shadowsize", "0")
    quality.set("offsamples", "0")
    for material in root.iter("material"):
        material.set("reflectance", "0")
    for light in root.iter("light"):
        light.set("castshadow", "false")
    return ET.tostring(root, encoding="unicode")


def add_side_camera(xml: str) -> str:
    """Add a camera named ``sideview`` to the world body if the model has none."""
    root = ET.fromstring(xml)
    if any(c.get("name") == "sideview" for c in root.iter("camera")):
        return xml
    worldbody = root.find("worldbody")
    if worldbody is None:
        raise SimError("model XML has no <worldbody> to hold a side camera")
    ET.SubElement(worldbody, "camera", _SIDE_CAMERA)
    return ET.tostring(root, encoding="unicode")


class SimEnv:
    """One robosuite task: reset by seed, step 7-D OSC actions, observe on demand."""

    def __init__(self, task: str, image_size: int = 128, seed: int | None = None,
                 render: bool = True):
        if task not in TASKS:
            raise SimError(f"unknown task {task!r}; known: {sorted(TASKS)}")
        if image_size < 16:
            raise SimError(f"image_size must be at least 16, got {image_size}")
        self.task = task
        self.spec = TASKS[task]
        self.instruction = self.spec.instruction
        self.horizon = self.spec.horizon
        self.image_size = image_size
        self.cameras = CAMERAS
        self.render = render
        # Building the model draws from the global RNGs (Lift's cube size): a fixed build
        # seed gives every env of a task the same model, so an episode seed replays the
        # same episode in any process (a recorded demo, a worker of `sparc eval`).
        _seed_globals(BUILD_SEED)
        self.env = robosuite.make(
            self.spec.env_name,
            robots="Panda",
            controller_configs=robosuite.load_composite_controller_config(
                controller="BASIC", robot="Panda"),
            has_renderer=False,
            has_offscreen_renderer=render,
            renderer="mujoco",  # robosuite's default mjviewer would set up an on-screen viewer
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=False,
            control_freq=CONTROL_FREQ,
            horizon=10**6,  # episodes end here (self.horizon), not inside robosuite
            ignore_done=True,
            # A hard reset rebuilds model, sim and GL context (1.1-1.5 s); a soft one
            # re-samples object placements in the same model.
            hard_reset=False,
        )
        # The first model was compiled in robosuite.make, before these processors
        # existed: rebuild once so the live sim has them.
        self.env.set_xml_processor(fast_render_xml)
        self.env.set_xml_processor(add_side_camera)
        self.env.hard_reset = True
        _seed_globals(BUILD_SEED)
        self.env.reset()
        self.env.hard_reset = False
        missing = [c for c in CAMERAS if c not in self.env.sim.model.camera_names]
        if missing:
            raise SimError(f"{task}: cameras {missing} missing from the model")
        self._obs: dict[str, np.ndarray] = {}
        self.steps = 0
        # No seed: an unpredictable first episode, as robosuite itself would give.
        self.reset(seed if seed is not None else int(np.random.SeedSequence().entropy % 2**31))

    def reset(self, seed: int) -> None:
        """Start an episode whose object placements and robot noise follow ``seed``."""
        # robosuite samples placements and initial joint noise from the global RNGs.
        _seed_globals(seed)
        self._obs = self.env.reset()
        self.steps = 0

    def step(self, action: np.ndarray) -> float:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise SimError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise SimError(f"action has non-finite entries: {action}")
        self._obs, reward, _, _ = self.env.step(np.clip(action, -1.0, 1.0))
        self.steps += 1
        return float(reward)

    def success(self) -> bool:
        # robosuite's own task criterion (what its reward and its demos use).
        return bool(self.env._check_success())

    def eef_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Gripper site position (3,) and rotation matrix (3, 3) in the world frame."""
        site = self.env.robots[0].eef_site_id["right"]
        data = self.env.sim.data
        return np.array(data.site_xpos[site]), np.array(data.site_xmat[site]).reshape(3, 3)

    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        """A body's position (3,) and rotation matrix (3, 3) in the world frame."""
        try:
            i = self.env.sim.model.body_name2id(body)
        except ValueError as e:
            raise SimError(f"{self.task}: no body named {body!r}") from e
        data = self.env.sim.data
        return np.array(data.body_xpos[i]), np.array(data.body_xmat[i]).reshape(3, 3)

    def state(self) -> np.ndarray:
        return np.concatenate([np.asarray(self._obs[k], np.float32).ravel()
                               for k in STATE_KEYS]).astype(np.float32)

    def finger_closing_speed(self) -> float:
        """m/s at which the gap between the fingers shrinks (closing ~0.1, settled ~0)."""
        qvel = np.asarray(self._obs["robot0_gripper_qvel"], np.float64)
        return float(qvel[1] - qvel[0])

    def render_camera(self, camera: str) -> np.ndarray:
        if not self.render:
            raise SimError("this env was made with render=False; it cannot render cameras")
        img = self.env.sim.render(camera_name=camera, width=self.image_size,
                                  height=self.image_size)
        # MuJoCo reads the framebuffer bottom row first; flip to row 0 = top (opencv).
        return np.ascontiguousarray(img[::-1])

    def observe(self, with_images: bool = True) -> Observation:
        images = {c: self.render_camera(c) for c in self.cameras} if with_images else {}
        return Observation(images=images, state=self.state(), instruction=self.instruction,
                           seq=self.steps, task=self.task)

    def sim_state(self) -> np.ndarray:
        """The flattened MuJoCo state (time, qpos, qvel), as robomimic stores it."""
        return np.asarray(self.env.sim.get_state().flatten(), np.float64)

    def snapshot(self) -> SimSnapshot:
        """What the next step depends on: MuJoCo's state and the plain attributes of the
        env, robot, controllers and gripper (the gripper's command ramps, OSC's goals)."""
        data = self.env.sim.data
        return SimSnapshot(
            [{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in vars(h).items()
              if _plain(v)} for h in self._holders()],
            {k: np.array(getattr(data, k)) for k in _SIM_ARRAYS}, float(data.time),
            dict(self._obs), self.steps)

    def restore(self, snap: SimSnapshot) -> None:
        """Continue from ``snap`` (taken in this env or in another of the same task).

        Not bit-exact: the forward pass that refreshes poses and contacts moves MuJoCo's
        solver warm start, and a trajectory continued from here drifts from the one
        never interrupted by a few millimetres over tens of steps. Branch in a second
        env to keep a replay exact."""
        holders = self._holders()
        if len(holders) != len(snap.attributes):
            raise SimError("snapshot is from an env with another robot set-up")
        for holder, attributes in zip(holders, snap.attributes, strict=True):
            for name, value in attributes.items():
                current = getattr(holder, name, None)
                if (isinstance(value, np.ndarray) and isinstance(current, np.ndarray)
                        and current.shape == value.shape):
                    current[...] = value  # in place: other objects may hold views of it
                else:
                    setattr(holder, name, value.copy() if isinstance(value, np.ndarray)
                            else value)
        data = self.env.sim.data
        for name, value in snap.sim.items():
            getattr(data, name)[...] = value
        data.time = snap.time
        self._obs = dict(snap.obs)
        self.steps = snap.steps
        self.env.sim.forward()

    def _holders(self) -> list:
        robot = self.env.robots[0]
        return [self.env, robot, robot.composite_controller, *robot.part_controllers.values(),
                *robot.gripper.values()]

    def close(self) -> None:
        self.env.close()


BUILD_SEED = 0


def _seed_globals(seed: int) -> None:
    np.random.seed(seed)
    random.seed(seed)


_SIM_ARRAYS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat",
               "qfrc_applied", "xfrc_applied")


def _plain(value) -> bool:
    return value is None or isinstance(value, (np.ndarray, bool, int, float, str, np.generic))


@dataclass
class SimSnapshot:
    """:meth:`SimEnv.snapshot`: restore it with :meth:`SimEnv.restore`."""

    attributes: list[dict]
    sim: dict[str, np.ndarray]
    time: float
    obs: dict[str, np.ndarray]
    steps: int


def env_args(tasks: list[str], image_size: int) -> dict:
    """robomimic's ``data.attrs["env_args"]`` (type 1 = robosuite) plus our own keys.

    One task gives its robosuite env name; several share a file as env "multi",
    each demo then naming its task in its attributes."""
    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks:
        raise SimError(f"unknown tasks {unknown}; known: {sorted(TASKS)}")
    return {
        "env_name": TASKS[tasks[0]].env_name if len(tasks) == 1 else "multi",
        "type": 1,
        "env_version": robosuite.__version__,
        "env_kwargs": {
            "robots": ["Panda"], "controller": "BASIC/OSC_POSE", "control_freq": CONTROL_FREQ,
            "camera_names": list(CAMERAS), "camera_heights": image_size,
            "camera_widths": image_size, "image_convention": "opencv", "hard_reset": False,
        },
        "tasks": {t: TASKS[t].env_name for t in tasks},
        "cameras": list(CAMERAS),
        "image_size": image_size,
        "control_freq": CONTROL_FREQ,
    }


def make_env(task: str, image_size: int = 128, seed: int | None = None,
             render: bool = True) -> SimEnv:
    """Build a task env; ``render=False`` skips the GL context (experts, fast evals)."""
    return SimEnv(task, image_size=image_size, seed=seed, render=render)
