"""What a daemon's main() needs around its work: signals, supervised threads, rejections.

(Shared by the edge, the server and the sim client; no torch, no MuJoCo.)
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Callable, Iterator

from sparc_stream.telemetry import Metrics

log = logging.getLogger(__name__)


@contextlib.contextmanager
def handle_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` (main thread only; elsewhere, e.g. in tests, a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame) -> None:
        log.info("%s: shutting down", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class Supervisor:
    """Runs the daemon's threads; one that dies of an unexpected error stops them all.

    The error is logged with its traceback and ``failed`` is set, so main() exits
    non-zero instead of serving on with a dead thread.
    """

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.failed: BaseException | None = None
        self._threads: list[threading.Thread] = []

    def start(self, name: str, target: Callable[[threading.Event], None]) -> None:
        t = threading.Thread(target=self._run, args=(name, target), name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _run(self, name: str, target: Callable[[threading.Event], None]) -> None:
        try:
            target(self.stop)
        except BaseException as e:  # noqa: BLE001  (logged, recorded, and the daemon stops)
            log.critical("thread %s died; stopping", name, exc_info=True)
            self.failed = e
            self.stop.set()

    def join(self, timeout: float = 5.0) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout)
            if t.is_alive():
                log.warning("thread %s did not stop within %.0f s", t.name, timeout)


def reject(metrics: Metrics, topic: str, reason: str, key: str, why: str) -> None:
    """Count and log a message this daemon refuses (after the wire decoder accepted it)."""
    n = metrics.reject(topic, reason)
    if n <= 10 or n % 1000 == 0:  # the first few, then one in a thousand: no log floods
        log.warning("rejected message on %s (%s, %d so far): %s", key, reason, n, why)


def error_reason(e: BaseException) -> str:
    """A counter tag for an exception: its type, prefixed by its package unless built in."""
    root = type(e).__module__.split(".")[0]
    name = type(e).__name__
    return name if root == "builtins" else f"{root}_{name}"


def unexpected(metrics: Metrics, stage: str, what: str, e: Exception) -> int:
    """Count and log an error no typed handler expected, caught at a message boundary.

    ``what`` names the message (robot, camera, seq); the caller drops it and serves
    on. Counted as ``errors.<stage>.<reason>``; the first few logs carry the traceback.
    """
    reason = error_reason(e)
    n = metrics.count(f"errors.{stage}.{reason}")
    if n <= 10 or n % 1000 == 0:
        log.error("%s: %s dropped after an unexpected %s (%d so far): %s", stage, what, reason,
                  n, e, exc_info=n <= 3)
    return n


def set_torch_threads(threads: int) -> None:
    """Cap torch's CPU threads if a learned codec brought torch in (classical ones do not)."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)
