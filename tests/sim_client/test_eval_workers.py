"""`sparc eval --workers N`: episodes over a process pool that stops with its parent."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.sim


def _children(pid: int) -> set[int]:
    out = set()
    for stat in pathlib.Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _eval(*args: str) -> list[str]:
    return [sys.executable, "-m", "sparc_stream.cli", "eval", "--task", "lift",
            "--workers", "2", "--threads", "1", *args]


def test_episodes_over_two_workers_come_back_in_seed_order(tmp_path):
    out = tmp_path / "eval.json"
    res = subprocess.run(_eval("--episodes", "3", "--max-steps", "4", "--json", str(out)),
                         capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    lift = json.loads(out.read_text())["tasks"]["lift"]
    assert [e["seed"] for e in lift["per_episode"]] == [42, 43, 44]
    assert all(e["steps"] == 4 for e in lift["per_episode"])


def test_sigterm_stops_the_workers_with_the_parent(tmp_path):
    proc = subprocess.Popen(_eval("--episodes", "40"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while len(workers) < 2 and time.monotonic() < deadline:
            workers = {p for p in _children(proc.pid) if _alive(p)}
            time.sleep(0.5)
        assert len(workers) >= 2, "the pool's workers never started"
        time.sleep(3)  # into their initializer or first episodes
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode != 0
        deadline = time.monotonic() + 30
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not any(_alive(p) for p in workers), err[-2000:]
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in workers | _children(proc.pid):
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
