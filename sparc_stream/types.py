"""Plain-numpy data shared by the sim, the edge, the server and the policy."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Camera names, in the order policies and datasets use them.
CAMERAS: tuple[str, ...] = ("agentview", "robot0_eye_in_hand", "sideview")
# Robot-state keys (robomimic names), concatenated in this order into `state`.
STATE_KEYS: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
STATE_DIM = 9  # 3 + 4 + 2
ACTION_DIM = 7  # OSC pose delta (dx, dy, dz, dax, day, daz) + gripper, each in [-1, 1]


@dataclass
class Observation:
    """What the policy sees at one control step."""

    images: dict[str, np.ndarray]  # camera -> HxWx3 uint8
    state: np.ndarray  # (STATE_DIM,) float32
    instruction: str
    seq: int = 0
    task: str = ""
    # Actions (d, ACTION_DIM) the robot executes from this observation's step on, before
    # the answer can arrive: a delay-aware policy continues from them. None: lockstep.
    committed: np.ndarray | None = None
    # The rest of the chunk the robot is executing, from this observation's step on (its
    # first len(committed) rows are the committed ones): inference-time RTC's soft target.
    previous: np.ndarray | None = None


@dataclass
class ActionChunk:
    """A chunk of future actions answering observation ``obs_seq``."""

    actions: np.ndarray  # (chunk, ACTION_DIM) float32
    obs_seq: int = 0
    timings: dict[str, float] = field(default_factory=dict)
