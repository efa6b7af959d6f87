"""Demonstrations in robomimic's HDF5 layout (numpy + h5py only: no MuJoCo, no torch).

    data/                       attrs: env_args (JSON), total (sum of num_samples)
      demo_0/                   attrs: num_samples, task, instruction, seed
        obs/<camera>_image      (T, H, W, 3) uint8
        obs/robot0_eef_pos      (T, 3)   and the other STATE_KEYS
        actions                 (T, 7) float32
        rewards                 (T,)  float32
        dones                   (T,)  uint8, 1 on the last step
        states                  (T, D) float64, MuJoCo states (optional, for replay)

`DemoWriter` writes this layout; `read_demos` / `iter_demos` read it back, and also
read robomimic datasets a user brings (no instruction: one is derived from the env
name; fewer cameras: only those present).
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from sparc_stream.types import ACTION_DIM, CAMERAS, STATE_DIM, STATE_KEYS

log = logging.getLogger(__name__)

STATE_SIZES: dict[str, int] = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
assert tuple(STATE_SIZES) == STATE_KEYS and sum(STATE_SIZES.values()) == STATE_DIM

IMAGE_SUFFIX = "_image"

# Instructions for robosuite env names, used when a dataset does not carry its own.
# Kept here (not imported from sim_client) so that reading needs no MuJoCo.
KNOWN_INSTRUCTIONS: dict[str, tuple[str, str]] = {
    "Lift": ("lift", "pick up the red cube"),
    "Stack": ("stack", "stack the red cube on top of the green cube"),
    "PickPlaceCan": ("pickplacecan", "pick up the can and place it in the other bin"),
}


class DatasetError(ValueError):
    """A file is not a demonstration dataset in the layout this module reads and writes."""


@dataclass
class Demo:
    task: str
    instruction: str
    images: dict[str, np.ndarray]  # camera -> (T, H, W, 3) uint8
    state: np.ndarray  # (T, STATE_DIM) float32
    actions: np.ndarray  # (T, ACTION_DIM) float32
    rewards: np.ndarray | None = None  # (T,) float32
    name: str = ""
    seed: int | None = None
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def instruction_for(env_name: str) -> tuple[str, str]:
    """(task, instruction) for an env name: ours where known, else words from the name."""
    if env_name in KNOWN_INSTRUCTIONS:
        return KNOWN_INSTRUCTIONS[env_name]
    words = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", " ", env_name).lower()
    return env_name.lower(), f"complete the {words} task"


def split_state(state: np.ndarray) -> dict[str, np.ndarray]:
    state = np.asarray(state, np.float32)
    if state.ndim != 2 or state.shape[1] != STATE_DIM:
        raise DatasetError(f"state must be (T, {STATE_DIM}), got {state.shape}")
    out, i = {}, 0
    for key, n in STATE_SIZES.items():
        out[key] = state[:, i:i + n]
        i += n
    return out


class DemoWriter:
    """Write demos one at a time; the file is valid (``total`` up to date) after each."""

    def __init__(self, path: str | os.PathLike, env_args: dict[str, Any],
                 compression: str | None = "gzip"):
        if compression not in (None, "gzip", "lzf"):
            raise DatasetError(f"compression must be gzip, lzf or None, got {compression!r}")
        self.path = os.fspath(path)
        self.env_args = env_args
        self.compression = compression
        self._file: h5py.File | None = None
        self.count = 0
        self.total = 0

    def __enter__(self) -> DemoWriter:
        parent = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(parent, exist_ok=True)
        self._file = h5py.File(self.path, "w")
        data = self._file.create_group("data")
        data.attrs["env_args"] = json.dumps(self.env_args)
        data.attrs["total"] = 0
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def add(self, task: str, instruction: str, images: dict[str, np.ndarray],
            state: np.ndarray, actions: np.ndarray, rewards: np.ndarray | None = None,
            seed: int | None = None, states: np.ndarray | None = None) -> str:
        """Append one demo; returns its group name."""
        if self._file is None:
            raise DatasetError("DemoWriter.add called outside its `with` block")
        actions = np.asarray(actions, np.float32)
        if actions.ndim != 2 or actions.shape[1] != ACTION_DIM or len(actions) == 0:
            raise DatasetError(f"actions must be (T>0, {ACTION_DIM}), got {actions.shape}")
        T = len(actions)
        parts = split_state(state)
        rewards = np.zeros(T, np.float32) if rewards is None else np.asarray(rewards, np.float32)
        for name, arr in [("state", np.asarray(state)), ("rewards", rewards),
                          *((f"{c}{IMAGE_SUFFIX}", im) for c, im in images.items())]:
            if len(arr) != T:
                raise DatasetError(f"{name} has {len(arr)} steps, actions have {T}")
        name = f"demo_{self.count}"
        g = self._file["data"].create_group(name)
        obs = g.create_group("obs")
        for cam, im in images.items():
            im = np.asarray(im)
            if im.dtype != np.uint8 or im.ndim != 4 or im.shape[3] != 3:
                raise DatasetError(f"{cam}: images must be (T, H, W, 3) uint8, "
                                   f"got {im.shape} {im.dtype}")
            # One chunk per frame: a training loader can read any frame on its own.
            obs.create_dataset(f"{cam}{IMAGE_SUFFIX}", data=im, chunks=(1, *im.shape[1:]),
                               compression=self.compression)
        for key, arr in parts.items():
            obs.create_dataset(key, data=arr)
        g.create_dataset("actions", data=actions)
        g.create_dataset("rewards", data=rewards)
        dones = np.zeros(T, np.uint8)
        dones[-1] = 1
        g.create_dataset("dones", data=dones)
        if states is not None:
            g.create_dataset("states", data=np.asarray(states, np.float64))
        g.attrs["num_samples"] = T
        g.attrs["task"] = task
        g.attrs["instruction"] = instruction
        if seed is not None:
            g.attrs["seed"] = int(seed)
        self.count += 1
        self.total += T
        self._file["data"].attrs["total"] = self.total
        self._file.flush()
        return name


    def add_from(self, paths: Sequence[str | os.PathLike]) -> int:
        """Copy every demo of other files written in this layout (say, by parallel
        recorders) into this one, ordered by seed; returns how many were copied."""
        if self._file is None:
            raise DatasetError("DemoWriter.add_from called outside its `with` block")
        sources = [_open(p) for p in paths]
        try:
            groups = [src["data"][n] for src in sources for n in _demo_names(src["data"])]
            groups.sort(key=lambda g: int(g.attrs.get("seed", -1)))
            for g in groups:
                name = f"demo_{self.count}"
                g.file.copy(g, self._file["data"], name=name)  # keeps chunks and compression
                self.count += 1
                self.total += int(g.attrs["num_samples"])
            self._file["data"].attrs["total"] = self.total
            self._file.flush()
        finally:
            for src in sources:
                src.close()
        return len(groups)


def _open(path: str | os.PathLike) -> h5py.File:
    if not os.path.exists(path):
        raise DatasetError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not an HDF5 file ({e})") from e
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        f.close()
        raise DatasetError(f"{path}: no 'data' group; not a robomimic-layout dataset")
    return f


def read_env_args(path: str | os.PathLike) -> dict[str, Any]:
    with _open(path) as f:
        return _env_args(f, path)


def _env_args(f: h5py.File, path) -> dict[str, Any]:
    raw = f["data"].attrs.get("env_args")
    if raw is None:
        return {}
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: data.attrs['env_args'] is not JSON ({e})") from e


def _demo_names(data: h5py.Group) -> list[str]:
    names = [n for n in data.keys() if re.fullmatch(r"demo_\d+", n)]
    return sorted(names, key=lambda n: int(n.split("_")[1]))


def _attr_str(attrs, key: str) -> str | None:
    v = attrs.get(key)
    if v is None:
        return None
    return v.decode() if isinstance(v, bytes) else str(v)


def _read_one(g: h5py.Group, name: str, env_name: str, cameras: Sequence[str] | None,
              load_images: bool, path) -> Demo:
    where = f"{path}:data/{name}"
    if "actions" not in g or "obs" not in g:
        raise DatasetError(f"{where}: needs 'actions' and 'obs'")
    actions = np.asarray(g["actions"], np.float32)
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
        raise DatasetError(f"{where}: actions must be (T, {ACTION_DIM}), got {actions.shape}")
    T = len(actions)
    obs = g["obs"]
    missing = [k for k in STATE_KEYS if k not in obs]
    if missing:
        raise DatasetError(f"{where}: obs lacks state keys {missing}")
    state = np.concatenate([np.asarray(obs[k], np.float32).reshape(T, -1) for k in STATE_KEYS], 1)
    if state.shape != (T, STATE_DIM):
        raise DatasetError(f"{where}: state is {state.shape}, expected ({T}, {STATE_DIM})")
    present = [k[: -len(IMAGE_SUFFIX)] for k in obs.keys() if k.endswith(IMAGE_SUFFIX)]
    order = [c for c in CAMERAS if c in present] + sorted(c for c in present if c not in CAMERAS)
    wanted = order if cameras is None else [c for c in cameras if c in present]
    images: dict[str, np.ndarray] = {}
    for cam in wanted if load_images else []:
        im = np.asarray(obs[f"{cam}{IMAGE_SUFFIX}"])
        if im.dtype != np.uint8 or im.ndim != 4 or im.shape[0] != T or im.shape[3] != 3:
            raise DatasetError(f"{where}: {cam} images are {im.shape} {im.dtype}, "
                               f"expected ({T}, H, W, 3) uint8")
        images[cam] = im
    default_task, default_instruction = instruction_for(env_name)
    seed = g.attrs.get("seed")
    return Demo(
        task=_attr_str(g.attrs, "task") or default_task,
        instruction=_attr_str(g.attrs, "instruction") or default_instruction,
        images=images, state=state, actions=actions,
        rewards=np.asarray(g["rewards"], np.float32) if "rewards" in g else None,
        name=name, seed=int(seed) if seed is not None else None,
        attrs={"cameras": order},
    )


def iter_demos(path: str | os.PathLike, cameras: Sequence[str] | None = None,
               load_images: bool = True) -> Iterator[Demo]:
    """Yield demos one at a time (a file of image demos need not fit in memory)."""
    with _open(path) as f:
        env_name = str(_env_args(f, path).get("env_name", "unknown"))
        names = _demo_names(f["data"])
        if not names:
            raise DatasetError(f"{path}: 'data' holds no demo_<i> groups")
        for name in names:
            yield _read_one(f["data"][name], name, env_name, cameras, load_images, path)


def read_demo(path: str | os.PathLike, name: str, cameras: Sequence[str] | None = None,
              load_images: bool = True) -> Demo:
    """One demo of a file by its group name (``demo_<i>``)."""
    with _open(path) as f:
        if name not in f["data"]:
            raise DatasetError(f"{path}: no demo {name!r}")
        env_name = str(_env_args(f, path).get("env_name", "unknown"))
        return _read_one(f["data"][name], name, env_name, cameras, load_images, path)


def read_demos(path: str | os.PathLike, cameras: Sequence[str] | None = None,
               load_images: bool = True) -> list[Demo]:
    return list(iter_demos(path, cameras=cameras, load_images=load_images))


def chunk_steps(index: np.ndarray, episode_end: np.ndarray,
                chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Step indices of the action chunks starting at ``index`` (B,) and their validity.

    Steps past the episode end repeat its last step and are marked invalid, so a batch
    keeps its shape and a loss can leave them out. ``episode_end`` is per step (exclusive).
    """
    steps = index[:, None] + np.arange(chunk)[None, :]
    end = episode_end[index, None]
    return np.minimum(steps, end - 1), steps < end
