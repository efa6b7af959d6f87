"""Tiny policies and synthetic demonstrations: fast, no simulator, no files but tmp_path.

Helpers are imported by the tests (``from policy_fixtures import ...``); the
fixtures are re-exported by ``conftest.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from server.policy.flow import FlowPolicy, FlowPolicyConfig
from server.policy.tokenizer import build_vocab
from sparc_stream.types import ACTION_DIM, CAMERAS, STATE_DIM, Observation

INSTRUCTIONS = {"lift": "pick up the red cube", "stack": "stack the red cube on the green cube"}
IMAGE = 32


@dataclass
class SyntheticDemo:
    """The fields a recorded demo has (sparc_stream.dataset.Demo), filled with random data."""

    task: str
    instruction: str
    images: dict
    state: np.ndarray
    actions: np.ndarray


def tiny_config(**overrides) -> FlowPolicyConfig:
    values = dict(image_size=IMAGE, input_size=16, d_model=32, n_layers=2, n_heads=4,
                  cnn_channels=(8, 16), cnn_strides=(2, 2), pool=2, chunk_size=16,
                  flow_steps=4, shift_pad=2, vocab=build_vocab(INSTRUCTIONS.values()))
    values.update(overrides)
    return FlowPolicyConfig(**values)


@pytest.fixture(autouse=True)
def _one_thread():
    # The machine is shared; tiny models gain nothing from more threads.
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture
def policy() -> FlowPolicy:
    torch.manual_seed(0)
    return FlowPolicy(tiny_config())


def synthetic_demos(n_per_task: int = 2, length: int = 20, seed: int = 0) -> list[SyntheticDemo]:
    rng = np.random.default_rng(seed)
    demos = []
    for task, instruction in INSTRUCTIONS.items():
        for _ in range(n_per_task):
            images = {c: rng.integers(0, 256, (length, IMAGE, IMAGE, 3), dtype=np.uint8)
                      for c in CAMERAS}
            state = rng.normal(size=(length, STATE_DIM)).astype(np.float32)
            actions = np.tanh(rng.normal(size=(length, ACTION_DIM))).astype(np.float32)
            demos.append(SyntheticDemo(task, instruction, images, state, actions))
    return demos


def observation(seed: int = 0, task: str = "lift") -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        images={c: rng.integers(0, 256, (IMAGE, IMAGE, 3), dtype=np.uint8) for c in CAMERAS},
        state=rng.normal(size=STATE_DIM).astype(np.float32),
        instruction=INSTRUCTIONS[task], seq=7, task=task,
    )


def batch(policy: FlowPolicy, b: int = 4, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    k = len(policy.cameras)
    return {
        "images": torch.rand(b, k, 3, IMAGE, IMAGE, generator=g),
        "state": torch.randn(b, STATE_DIM, generator=g),
        "instruction_ids": policy.tokenize([INSTRUCTIONS["lift"]] * (b // 2)
                                           + [INSTRUCTIONS["stack"]] * (b - b // 2)),
        "actions": torch.rand(b, policy.chunk_size, ACTION_DIM, generator=g) * 2 - 1,
    }


def fit(policy: FlowPolicy, data: dict, steps: int, lr: float) -> None:
    """Overfit ``data`` for ``steps`` Adam steps, step k drawing its noise from seed k."""
    opt = torch.optim.AdamW(policy.parameters(), lr=lr)
    policy.train()
    for step in range(steps):
        loss = policy.action_loss(data, generator=torch.Generator().manual_seed(step))
        opt.zero_grad()
        loss.backward()
        opt.step()
