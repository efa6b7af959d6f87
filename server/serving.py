"""The policy the server serves, and the drop-oldest hand-over to its thread.

``--policy openpi:HOST:PORT`` forwards every observation to an openpi websocket
policy server (``server.policy.openpi``). ``--policy default`` is the project's
flow-matching chunk policy, loaded from
``--policy-path`` or, when that is empty, the shipped
``server/zoo/default_policy.safetensors`` (with its ``.json`` sidecar). Until
that file is shipped the server refuses to start with an error naming it.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import threading
from typing import Any

from server import DEFAULT_POLICY
from server.policy.base import Policy
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import ServerConfig

log = logging.getLogger(__name__)

POLICIES = ("default",)
# Options of the default policy that change inference only (not the weights).
INFERENCE_OPTIONS = ("flow_steps", "seed", "guidance", "guidance_beta")


class PolicyNotFound(ConfigError):
    """No policy weights where the server was told (or expected) to find them."""


def load_serving_policy(cfg: ServerConfig) -> Policy:
    if cfg.policy.startswith("openpi:"):  # a remote policy server (server.policy.openpi)
        from server.policy.openpi import OpenpiPolicy

        return OpenpiPolicy.from_spec(cfg.policy, cfg.policy_options)
    if cfg.policy not in POLICIES:
        raise ConfigError(f"policy={cfg.policy!r} is not one of {POLICIES} or openpi:HOST:PORT")
    path = pathlib.Path(cfg.policy_path) if cfg.policy_path else DEFAULT_POLICY
    if not path.exists():
        hint = ("train one with `sparc train policy` and ship it with `sparc export policy "
                "--out server/zoo/default_policy`, or pass --policy-path"
                if not cfg.policy_path else "check --policy-path")
        raise PolicyNotFound(f"no policy weights at {path}: {hint}")
    unknown = sorted(set(cfg.policy_options) - set(INFERENCE_OPTIONS))
    if unknown:
        raise ConfigError(f"policy option(s) {unknown} unknown; the default policy takes "
                          f"{list(INFERENCE_OPTIONS)}")
    check_device(cfg.device)
    from server.policy import load_policy  # torch and the model: only once the file exists

    policy = load_policy(path, device=cfg.device)
    return with_options(policy, cfg.policy_options)


def check_device(device: str) -> None:
    """Refuse a torch device this machine lacks (``cuda`` without CUDA) before loading onto it."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as e:
        raise ConfigError(f"device={device!r} is not a torch device ({e})") from e
    if dev.type == "cpu":
        return
    if dev.type != "cuda":
        raise ConfigError(f"device={device!r}: the server runs on cpu or cuda[:N]")
    if not torch.cuda.is_available():
        why = ("no CUDA device is visible" if torch.version.cuda else
               f"this torch ({torch.__version__}) is built without CUDA")
        raise ConfigError(f"device={device!r}: {why}; use --device cpu")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"device={device!r}: this machine has "
                          f"{torch.cuda.device_count()} CUDA device(s)")


def with_options(policy: Any, options: dict[str, Any]) -> Any:
    if options:
        try:
            config = dataclasses.replace(policy.config, **options)
            config.validate()
        except (TypeError, ValueError) as e:
            raise ConfigError(f"bad policy options {options}: {e}") from e
        policy.config = config
    return policy


def check_cameras(policy: Policy, cameras: tuple[str, ...]) -> None:
    missing = [c for c in policy.cameras if c not in cameras]
    if missing:
        raise ConfigError(f"the policy reads cameras {list(policy.cameras)}; {missing} are not "
                          f"in --cameras {list(cameras)}")


class LatestSlot:
    """A queue of size one: ``put`` replaces what is there (drop-oldest), ``get`` waits.

    Between the decoder and the policy there is never a backlog: the policy
    always runs on the newest complete observation.
    """

    def __init__(self) -> None:
        self._item: Any = None
        self._full = False
        self._cond = threading.Condition()

    def put(self, item: Any) -> Any:
        """Store ``item``; return the one it replaced (None if the slot was empty)."""
        with self._cond:
            old = self._item if self._full else None
            self._item, self._full = item, True
            self._cond.notify()
            return old

    def get(self, timeout: float) -> Any:
        """The item, or None after ``timeout`` seconds with nothing put."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._full, timeout):
                return None
            item, self._item, self._full = self._item, None, False
            return item
