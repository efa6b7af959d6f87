"""Demonstrations as policy training samples: (frame t, expert chunk t..t+chunk-1).

All frames are held in memory, area-downscaled once to the policy's input size
(what :func:`server.policy.modules.resize` would do inside the policy, so the
model sees the same pixels in training and serving, up to uint8 rounding).
At 64² that is ~36 KB per step for three cameras: 60 demos x 3 tasks fit in a
few hundred MB.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from server.policy.base import PolicyInputError
from server.policy.modules import resize
from sparc_stream.dataset import chunk_steps

log = logging.getLogger(__name__)


@dataclass
class CorrectionData:
    """Chunks labelled off the demos' own actions (`sparc corrections`): each observes a
    demo frame, starts with ``delay`` committed actions and goes on with an expert's."""

    frame: np.ndarray  # (M,) int64, index into the ChunkData frames
    actions: np.ndarray  # (M, chunk, action_dim) float32
    delay: np.ndarray  # (M,) int64

    def __len__(self) -> int:
        return len(self.frame)


@dataclass
class ChunkData:
    images: np.ndarray  # (N, K, 3, s, s) uint8
    state: np.ndarray  # (N, state_dim) float32
    actions: np.ndarray  # (N, action_dim) float32
    episode: np.ndarray  # (N,) int64, index into `instructions`
    episode_end: np.ndarray  # (N,) int64, exclusive end of the frame's episode
    instructions: list[str]  # per episode
    tasks: list[str]  # per episode
    corrections: CorrectionData | None = None
    # Frames from here on came with corrections (`sparc dagger`): they have no expert
    # chunk of their own and are never drawn as demo samples. None: all are demo frames.
    demo_frames: int | None = None

    def __len__(self) -> int:
        return len(self.state)

    def summary(self) -> dict[str, Any]:
        per_task: dict[str, dict[str, int]] = {}
        for e, task in enumerate(self.tasks):
            d = per_task.setdefault(task, {"episodes": 0, "steps": 0})
            d["episodes"] += 1
            d["steps"] += int((self.episode == e).sum())
        out = {"frames": len(self), "episodes": len(self.tasks), "per_task": per_task}
        if self.corrections is not None:
            tasks = np.asarray(self.tasks)[self.episode[self.corrections.frame]]
            out["corrections"] = {t: int((tasks == t).sum()) for t in sorted(set(tasks))}
        return out

    def episode_starts(self) -> np.ndarray:
        """First frame index of each episode."""
        return np.r_[0, np.flatnonzero(np.diff(self.episode)) + 1]


def _downscale(frames: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, 3, size, size) uint8, in slices to bound memory."""
    out = []
    for start in range(0, len(frames), 256):
        x = torch.from_numpy(np.ascontiguousarray(frames[start:start + 256]))
        x = resize(x.permute(0, 3, 1, 2).float() / 255.0, size)
        out.append((x * 255.0).round().clamp(0, 255).to(torch.uint8).numpy())
    return np.concatenate(out) if out else np.zeros((0, 3, size, size), np.uint8)


def build_chunk_data(demos: Iterable[Any], cameras: Sequence[str], size: int) -> ChunkData:
    """Stack demos (objects with task, instruction, images, state, actions) into one array set."""
    images, states, actions, episode, ends = [], [], [], [], []
    instructions, tasks = [], []
    n = 0
    for e, demo in enumerate(demos):
        t = len(demo.actions)
        missing = [c for c in cameras if c not in demo.images]
        if missing:
            raise PolicyInputError(f"demo {e} ({demo.task}) lacks cameras {missing}")
        if t == 0 or len(demo.state) != t or any(len(demo.images[c]) != t for c in cameras):
            raise PolicyInputError(f"demo {e} ({demo.task}): images, state and actions "
                                   f"disagree on length or are empty")
        images.append(np.stack([_downscale(demo.images[c], size) for c in cameras], axis=1))
        states.append(np.asarray(demo.state, np.float32))
        actions.append(np.asarray(demo.actions, np.float32))
        episode.append(np.full(t, e, np.int64))
        ends.append(np.full(t, n + t, np.int64))
        instructions.append(demo.instruction)
        tasks.append(demo.task)
        n += t
    if not tasks:
        raise PolicyInputError("no demonstrations to train on")
    return ChunkData(np.concatenate(images), np.concatenate(states), np.concatenate(actions),
                     np.concatenate(episode), np.concatenate(ends), instructions, tasks)


def normalization_stats(data: ChunkData) -> dict[str, np.ndarray]:
    return {
        "state_mean": data.state.mean(0), "state_std": data.state.std(0),
        "action_mean": data.actions.mean(0), "action_std": data.actions.std(0),
    }


def make_batch(data: ChunkData, index: np.ndarray, chunk: int,
               instruction_ids: torch.Tensor) -> dict[str, torch.Tensor]:
    """The ``action_loss`` batch for frames ``index``; chunks past an episode end are masked."""
    steps, valid = chunk_steps(index, data.episode_end, chunk)
    return {
        "images": torch.from_numpy(data.images[index]).float() / 255.0,
        "state": torch.from_numpy(data.state[index]),
        "instruction_ids": instruction_ids[torch.from_numpy(data.episode[index])],
        "actions": torch.from_numpy(data.actions[steps]),
        "action_mask": torch.from_numpy(valid),
    }


def load_corrections(paths: Sequence[str], data: ChunkData,
                     demo_keys: Sequence[tuple[str, str]]) -> CorrectionData:
    """The corrections files' samples, tied to the frames of ``data``; ``demo_keys`` is
    (resolved demo file, demo name) per episode of ``data``, in order. Groups that carry
    their own frames (`sparc dagger`) are appended to ``data`` as frames of their own."""
    import pathlib

    import h5py

    where = {key: e for e, key in enumerate(demo_keys)}
    starts = data.episode_starts()
    if data.demo_frames is None:
        data.demo_frames = len(data)
    own = _OwnFrames(data)
    frames, actions, delays = [], [], []
    for path in paths:
        with h5py.File(path, "r") as f:
            source = str(pathlib.Path(str(f.attrs.get("source", ""))).resolve())
            for name in f.keys():
                g = f[name]
                step = np.asarray(g["step"], np.int64)
                if "images" in g:
                    start, end = own.add(g, f"{path}:{name}")
                else:
                    e = where.get((source, name))
                    if e is None:
                        raise PolicyInputError(f"{path}: {name} of {source} is not among the "
                                               f"demonstrations trained on; pass that file to "
                                               f"--data")
                    start, end = starts[e], data.episode_end[starts[e]]
                if len(step) and step.max() >= end - start:
                    raise PolicyInputError(f"{path}: {name} has steps past its demo's end")
                frames.append(start + step)
                actions.append(np.asarray(g["actions"], np.float32))
                delays.append(np.asarray(g["delay"], np.int64))
    if not frames:
        raise PolicyInputError(f"no corrections in {list(paths)}")
    own.append_to(data)
    return CorrectionData(np.concatenate(frames), np.concatenate(actions),
                          np.concatenate(delays))


class _OwnFrames:
    """Frames that came with corrections (`sparc dagger` groups), one episode per group,
    gathered so that ``data``'s arrays grow once, not once per group."""

    def __init__(self, data: ChunkData):
        self.first, self.size = len(data), data.images.shape[-1]
        self.cameras = data.images.shape[1]
        self.images, self.state, self.tasks, self.instructions = [], [], [], []
        self.n = 0

    def add(self, g, where: str) -> tuple[int, int]:
        """Take a group's frames; their (start, end) frame indices once appended."""
        from sparc_stream.types import CAMERAS

        names = set(g["images"].keys())
        if len(names) != self.cameras or not names <= set(CAMERAS):
            raise PolicyInputError(f"{where}: cameras {sorted(names)}, the demos have "
                                   f"{self.cameras} of {list(CAMERAS)}")
        order = [c for c in CAMERAS if c in names]
        self.images.append(np.stack([_downscale(np.asarray(g["images"][c]), self.size)
                                     for c in order], axis=1))
        self.state.append(np.asarray(g["state"], np.float32))
        self.tasks.append(str(g.attrs["task"]))
        self.instructions.append(str(g.attrs["instruction"]))
        start = self.first + self.n
        self.n += len(self.state[-1])
        return start, start + len(self.state[-1])

    def append_to(self, data: ChunkData) -> None:
        if not self.n:
            return
        first_episode = len(data.tasks)
        lengths = [len(s) for s in self.state]
        ends = self.first + np.cumsum(lengths)
        data.instructions.extend(self.instructions)
        data.tasks.extend(self.tasks)
        data.images = np.concatenate([data.images, *self.images])
        data.state = np.concatenate([data.state, *self.state])
        data.actions = np.concatenate([data.actions, np.zeros((self.n, data.actions.shape[1]),
                                                              np.float32)])
        data.episode = np.concatenate([data.episode, np.repeat(
            np.arange(first_episode, first_episode + len(lengths)), lengths)])
        data.episode_end = np.concatenate([data.episode_end, np.repeat(ends, lengths)])


def make_correction_batch(data: ChunkData, index: np.ndarray,
                          instruction_ids: torch.Tensor) -> dict[str, torch.Tensor]:
    """The ``action_loss`` batch of correction samples ``index``, their delays fixed."""
    c = data.corrections
    frames = c.frame[index]
    return {
        "images": torch.from_numpy(data.images[frames]).float() / 255.0,
        "state": torch.from_numpy(data.state[frames]),
        "instruction_ids": instruction_ids[torch.from_numpy(data.episode[frames])],
        "actions": torch.from_numpy(c.actions[index]),
        "action_mask": torch.ones(c.actions[index].shape[:2], dtype=torch.bool),
        "delay": torch.from_numpy(c.delay[index]),
    }
