"""Child processes for `sparc demo`: start, watch, stop, and show a dead one's log.

Each child runs in its own process group with its output in a log file, so
Ctrl-C reaches the demo alone and the demo decides the order of shutdown
(the sim first, so it writes its results; then the edge and the server):
SIGTERM to the group, SIGKILL after a timeout.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pathlib
import signal
import subprocess
import threading
import time
from collections.abc import Iterable, Sequence

log = logging.getLogger(__name__)


class ChildFailed(RuntimeError):
    """A child process exited when it should not have; the text holds its log tail."""


class Child:
    def __init__(self, name: str, argv: Sequence[str], log_path: pathlib.Path,
                 env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = list(argv)
        self.log_path = pathlib.Path(log_path)
        self._env = env
        self.proc: subprocess.Popen | None = None
        self._terminated = False

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "wb") as out:
            # The child holds its own copy of the file descriptor: closing ours is fine.
            self.proc = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, env=self._env,
                                         process_group=0)
        log.info("started %s (pid %d), log %s", self.name, self.proc.pid, self.log_path)

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def terminate(self) -> None:
        """SIGTERM to the child's group (it and anything it started), once: a daemon takes
        a second signal as "stop now" and would skip its clean shutdown."""
        if self.proc is not None and self.proc.poll() is None and not self._terminated:
            self._terminated = True
            self._signal(signal.SIGTERM)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL if the child is still there after ``timeout``; its code."""
        if self.proc is None:
            return None
        self.terminate()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s of SIGTERM: killing it",
                        self.name, timeout)
            self._signal(signal.SIGKILL)
            self.proc.wait()
        return self.proc.returncode

    def _signal(self, sig: signal.Signals) -> None:
        try:
            os.killpg(self.proc.pid, sig)  # its group: grandchildren too
        except ProcessLookupError:  # gone between poll() and here
            pass

    def tail(self, lines: int = 40) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return "(no log)"
        return "\n".join(text.splitlines()[-lines:])

    def failure(self, lines: int = 40) -> ChildFailed:
        return ChildFailed(f"{self.name} exited with code {self.poll()}; last lines of "
                           f"{self.log_path}:\n{self.tail(lines)}")


class Group:
    """Children that live and die together: the first one to die unasked fails the group."""

    def __init__(self, children: Iterable[Child]) -> None:
        self.children = list(children)

    def start(self) -> None:
        for child in self.children:
            child.start()

    def check(self, allowed: Iterable[str] = ()) -> None:
        """Raise :class:`ChildFailed` for a child that has exited, except those ``allowed``."""
        allowed = set(allowed)
        for child in self.children:
            if child.name not in allowed and child.poll() is not None:
                raise child.failure()

    def wait_for(self, name: str, timeout: float | None, poll_s: float = 0.2) -> int:
        """Wait until child ``name`` exits (its code) while the others stay up."""
        target = next(c for c in self.children if c.name == name)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self.check(allowed=(name,))
            code = target.poll()
            if code is not None:
                return code
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"{name} still running after {timeout:.0f} s")
            time.sleep(poll_s)

    def stop(self, timeout: float = 10.0) -> dict[str, int | None]:
        """SIGTERM to every child at once (the last started first), SIGKILL to those still
        up after ``timeout``; their exit codes."""
        order = list(reversed(self.children))
        for child in order:
            child.terminate()
        deadline = time.monotonic() + timeout
        return {c.name: c.stop(max(0.0, deadline - time.monotonic())) for c in order}


def raise_interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


@contextlib.contextmanager
def sigterm_interrupts():
    """SIGTERM raises KeyboardInterrupt inside (main thread only; elsewhere a no-op), so
    ``with`` blocks unwind and stop what they started (children, a process pool)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
