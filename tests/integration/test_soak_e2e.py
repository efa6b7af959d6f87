"""`sparc bench soak` end to end: the real sim, edge, relay and server streaming with faults.

Slow: 40 s of Lift through a relay that drops, corrupts and reorders must keep every daemon
up, sample them all, decode frames and show the faults in the counts (injected by the
relay, and drops and refreshes counted by the daemons); a server killed mid-soak must be
reported with its exit code and fail the command.
"""

from __future__ import annotations

import csv
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

SPARC = [sys.executable, "-m", "sparc_stream.cli"]
FAULTS = "drop=0.03,corrupt=0.01,reorder=0.02,delay_ms=10"


def soak_argv(out: pathlib.Path, seconds: float) -> list[str]:
    return [*SPARC, "bench", "soak", "--seconds", f"{seconds:g}", "--sample-s", "4",
            "--faults", FAULTS, "--out", str(out)]


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_soak_with_faults_keeps_every_daemon_up_and_counts_the_faults(tmp_path):
    run = subprocess.run(soak_argv(tmp_path, 40), capture_output=True, text=True, timeout=400)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "daemon exits none" in run.stdout
    report = json.loads((tmp_path / "soak.json").read_text())
    assert report["ok"] and report["exits"] == [] and report["failure"] is None
    assert report["exit_codes"] == {"relay": 0, "server": 0, "edge": 0, "sim": 130}
    s, c = report["summary"], report["counts"]
    assert s["streamed_s"] >= 35 and s["streaming_samples"] >= 9
    for p in ("sim", "edge", "server", "relay"):
        assert s["rss"][p]["first_mib"] > 10, p
        assert s["rss"][p]["slope_mib_per_min_second_half"] is not None, p
    assert c["frames"]["decoded_by_server"] > 0 and s["throughput"]["frames_decoded_per_s"] > 0
    assert s["obs_to_action_ms"]["n"] > 0 and s["obs_to_action_ms"]["p99"] is not None
    inj = c["injected_by_relay"]
    assert inj["dropped"] > 0 and inj["total"] >= inj["dropped"]
    # What was lost shows up on the daemons' side: frames and observations dropped,
    # streams broken and refreshed.
    server = c["counted_by_daemons"]["server"]
    assert any(k.startswith("dropped.") for k in server), server
    assert c["refreshes"]["requested_by_server"] > 0
    assert c["refreshes"]["served_by_edge"] > 0
    with (tmp_path / "soak.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == s["samples"] and all(r["alive_server"] == "True" for r in rows)
    assert (tmp_path / "soak.png").stat().st_size > 0


def _pid_of(role: str, marker: str) -> int | None:
    """The daemon ``role`` whose command line names ``marker`` (its run's directory)."""
    for proc in pathlib.Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:  # gone, or not ours to read
            continue
        words = [a.decode(errors="replace") for a in argv]
        if role in words and any(marker in w for w in words) and "sparc_stream.cli" in words:
            return int(proc.name)
    return None


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_a_daemon_that_dies_mid_soak_is_reported_and_fails_the_command(tmp_path):
    proc = subprocess.Popen(soak_argv(tmp_path, 120), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        seen = []
        for line in proc.stdout:
            seen.append(line)
            if "streaming after" in line:
                break
        else:
            pytest.fail("the soak never streamed:\n" + "".join(seen[-40:]))
        time.sleep(5)
        pid = _pid_of("server", str(tmp_path))
        assert pid is not None, "no server process of this soak"
        os.kill(pid, signal.SIGKILL)
        rest = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(30)
    assert proc.returncode == 1, "".join(seen) + rest
    report = json.loads((tmp_path / "soak.json").read_text())
    assert not report["ok"]
    (exit_,) = report["exits"]
    assert exit_["process"] == "server" and exit_["code"] == -signal.SIGKILL
    assert report["summary"]["streamed_s"] < 60  # it ended the soak at once
    assert "server exited with code -9" in rest
