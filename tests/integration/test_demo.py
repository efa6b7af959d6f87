"""`sparc demo`: process supervision (fast) and the whole demo with the shipped weights (slow)."""

from __future__ import annotations

import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from sparc_stream import demo, demo_report
from sparc_stream.config import ConfigError
from sparc_stream.procs import Child, ChildFailed, Group

ROOT = pathlib.Path(__file__).parents[2]
SHIPPED_POLICY = ROOT / "server" / "zoo" / "default_policy.safetensors"


def py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_a_child_that_dies_fails_the_group_with_its_log_and_the_others_stop(tmp_path):
    group = Group([Child("server", py("import time; time.sleep(60)"), tmp_path / "s.log"),
                   Child("edge", py("print('edge: bad weights, giving up'); raise SystemExit(3)"),
                         tmp_path / "e.log"),
                   Child("sim", py("import time; time.sleep(60)"), tmp_path / "m.log")])
    group.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(ChildFailed, match="edge exited with code 3") as err:
            group.wait_for("sim", timeout=20)
    finally:
        codes = group.stop(timeout=5)
    assert "edge: bad weights, giving up" in str(err.value)
    assert codes["server"] == codes["sim"] == -15  # stopped by SIGTERM, not left behind
    assert all(gone(c.pid) for c in group.children)
    assert time.monotonic() - t0 < 15


def test_stop_sends_one_sigterm_and_waits_for_a_clean_exit(tmp_path):
    # A handler that counts: a daemon takes a second SIGTERM as "stop now".
    code = ("import signal, sys, time\n"
            "n = []\n"
            "signal.signal(signal.SIGTERM, lambda *a: n.append(1))\n"
            "print('up', flush=True)\n"
            "while not n: time.sleep(0.01)\n"
            "time.sleep(0.5)\n"
            "print('sigterms', len(n), flush=True)\n")
    group = Group([Child(f"c{i}", py(code), tmp_path / f"c{i}.log") for i in range(2)])
    group.start()
    deadline = time.monotonic() + 10
    while not all("up" in c.tail() for c in group.children) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert group.stop(timeout=10) == {"c1": 0, "c0": 0}
    assert all("sigterms 1" in c.tail() for c in group.children)


def test_a_child_that_ignores_sigterm_is_killed(tmp_path):
    code = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"  # noqa: E501
    child = Child("stubborn", py(code), tmp_path / "x.log")
    child.start()
    deadline = time.monotonic() + 10
    while "up" not in child.tail() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert child.stop(timeout=0.5) == -9
    assert gone(child.pid)


def test_demo_fails_with_the_log_of_the_child_that_died(tmp_path):
    # The edge refuses an unknown codec at once (the server would take seconds to import
    # torch first); the demo must stop the sim and the server and show the edge's log.
    t0 = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "sparc_stream.cli", "demo", "--episodes", "1", "--workdir",
         str(tmp_path), "--codec", "no_such_codec"],
        capture_output=True, text=True, timeout=120)
    assert out.returncode == demo.EXIT_FAILED, out.stderr[-2000:]
    assert "edge exited with code 2" in out.stderr
    assert "unknown codec 'no_such_codec'" in out.stderr  # the child's own log line
    for name in ("sim", "edge", "server"):
        assert (tmp_path / f"{name}.log").exists()
    assert time.monotonic() - t0 < 60


def test_ctrl_c_stops_the_demo_and_every_child(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "sparc_stream.cli", "demo", "--episodes", "1", "--workdir",
         str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not all(
            (tmp_path / f"{n}.log").exists() for n in ("sim", "edge", "server")):
        time.sleep(0.1)
    time.sleep(1.0)  # the children are importing their libraries now
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == demo.EXIT_INTERRUPTED, err[-2000:]
    pids = [int(m) for m in re.findall(r"started \w+ \(pid (\d+)\)", err)]
    assert len(pids) == 3 and all(gone(pid) for pid in pids)
    assert "every child stopped" in err


def test_demo_transport_matches_the_shipped_peer_config():
    shipped = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / "peer.json5"))
    ours = zenoh.Config.from_json5(json.dumps({"transport": demo.TRANSPORT}))
    for key in ("transport/link/tx/queue", "transport/shared_memory/enabled"):
        assert json.loads(shipped.get_json(key)) == json.loads(ours.get_json(key))


def test_codec_options_go_to_the_side_that_takes_them():
    assert demo.split_codec_options("jpeg", {"quality": "50"}) == ({"quality": "50"}, {})
    with pytest.raises(ConfigError, match="takes no option"):
        demo.split_codec_options("jpeg", {"qualty": "50"})


def test_summary_adds_up_the_cameras():
    cams = ("a", "b")
    rec = {"seq": 1, "capture_ms": 10.0, "e2e_ms": 100.0, "obs_bytes": 200, "raw_bytes": 9,
           "late_steps": 5,
           "server": {"encode_ms.a": 5.0, "encode_ms.b": 7.0, "decode_ms.a": 1.0,
                      "decode_ms.b": 2.0, "network_ms.a": 0.5, "network_ms.b": 1.5,
                      "policy_ms": 30.0, "latent_bytes.a": 64, "latent_bytes.b": 128,
                      "wire_bytes.a": 300, "wire_bytes.b": 400, "payload_bytes.a": 70,
                      "payload_bytes.b": 130}}
    sim = {"observations": [rec], "episodes": [
        {"seed": 42, "success": True, "steps": 50, "stalls": 3, "timeouts": 0,
         "observations": 1}]}
    s = demo_report.summarize(sim, cams, 32, 32)
    lat = s["latency_ms"]
    assert lat["encode"]["p50"] == 12.0 and lat["decode"]["p50"] == 3.0
    assert lat["network"]["p50"] == 1.0 and lat["policy"]["p50"] == 30.0
    assert s["bpp"]["mean"] == pytest.approx((64 + 128) * 8 / (32 * 32) / 2)
    assert s["wire_bytes_per_obs"]["mean"] == 900 and s["success_rate"] == 1.0
    assert s["answer_delay_steps"]["p50"] == 5
    assert "sim_speed" not in s  # lockstep: no wall clock to keep up with
    table = demo_report.format_table(s, "t")
    assert "end-to-end" in table and "1/1" in table
    assert "answer delay        5 control steps p50" in table
    # 50 steps in 3.125 s at 20 Hz: the loop kept 0.8 of real time
    realtime = {**sim, "run_mode": "realtime", "control_freq": 20.0,
                "episodes": [{**sim["episodes"][0], "wall_s": 3.125}]}
    s = demo_report.summarize(realtime, cams, 32, 32)
    assert s["sim_speed"] == pytest.approx(0.8)
    assert "the sim ran at 0.80 x real time" in demo_report.format_table(s, "t")


SWEEP = ROOT / "results" / "sweep_shipped"


@pytest.mark.sim
def test_the_readme_main_job_succeeds_at_the_shipped_codecs_rate(tmp_path):
    # `sparc demo` as the README runs it, one episode: three processes, real Zenoh, real
    # rendering, the shipped codec (the zoo's `sparc`) and policy. Lift seed 42 succeeds
    # lockstep (30/30 on seeds 42-71 in the sweep's cell of that codec).
    from codec.zoo import alias_of, load

    shipped = load("sparc")
    cell = json.loads((SWEEP / f"sparc_weights={alias_of('sparc')}" / "lift.json").read_text())
    policy = json.loads(SHIPPED_POLICY.with_suffix(".json").read_text())
    t0 = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "sparc_stream.cli", "demo", "--episodes", "1", "--workdir",
         str(tmp_path), "--json", str(tmp_path / "demo.json")],
        capture_output=True, text=True, timeout=240)
    wall = time.monotonic() - t0
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads((tmp_path / "demo.json").read_text())
    assert report["summary"]["successes"] == report["summary"]["episodes"] == 1, out.stdout
    # The frames were coded by the shipped weights, and the policy was the shipped one.
    assert (report["codec"]["model"], report["codec"]["weights_hash"]) == (
        shipped.model_id, shipped.weights_hash)
    assert f"weights {policy['weights_hash'][:12]}" in (tmp_path / "server.log").read_text()
    # Latent bytes (y + z) per observation, from the server's own per-frame figures, against
    # the codec's closed-loop Lift rate in the sweep (mean bpp over every frame sent).
    sim = json.loads((tmp_path / "sim.json").read_text())
    cams = sim["cameras"]
    per_obs = [sum(o["server"][f"latent_bytes.{c}"] for c in cams) for o in sim["observations"]]
    expected = cell["result"]["mean_bpp"] * 128 * 128 / 8 * len(cams)
    assert per_obs and abs(np.mean(per_obs) / expected - 1) < 0.2, (np.mean(per_obs), expected)
    assert wall < 120, f"the one-episode demo took {wall:.0f} s"


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED_POLICY.exists(), reason="no shipped policy in server/zoo")
def test_the_demo_runs_end_to_end_with_the_shipped_weights(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "sparc_stream.cli", "demo", "--episodes", "1", "--workdir",
         str(tmp_path), "--json", str(tmp_path / "demo.json"), "--rerun",
         str(tmp_path / "demo.rrd")], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads((tmp_path / "demo.json").read_text())
    s = report["summary"]
    assert s["episodes"] == 1 and s["chunks"] > 0 and s["bpp"]["mean"] > 0
    assert all(s["latency_ms"][stage]["n"] > 0 for stage in demo_report.STAGES)
    assert "end-to-end" in out.stdout
    assert report["rerun"]["frames_decoded"] > 0 and report["rerun"]["joined"]
    # One file holds the server's live part: decoded frames and bit allocation per camera.
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(tmp_path / "demo.rrd").stream().to_chunks():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    for cam in report["sim"]["cameras"]:
        for what in ("decoded", "bits", "mask"):
            assert rows.get(f"/server/{cam}/{what}", 0) >= s["chunks"], (cam, what)
    assert rows.get("/latency/server/policy_ms", 0) >= s["chunks"]


def test_real_time_options_reach_the_daemon_that_acts_on_them(tmp_path):
    """Guidance and the flow steps go to the server as policy options, observations in
    flight and the emulated latency to the sim, camera batching to edge and server; left
    at their defaults, nothing extra is passed."""
    import argparse

    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    args = parser.parse_args(["--run-mode", "realtime", "--guidance", "rtc", "--flow-steps", "5",
                              "--max-in-flight", "3", "--extra-latency-ms", "400",
                              "--batch-cameras"])
    eps = {r: f"tcp/127.0.0.1:{7000 + i}" for i, r in enumerate(("observer", *demo.ROLES))}
    argv = demo.child_argvs(args, eps, tmp_path, tmp_path / "z.json5", {}, {})
    server, sim = argv["server"], argv["sim"]
    at = server.index("--policy-options")
    assert server[at + 1:at + 3] == ["guidance=rtc", "flow_steps=5"]
    assert sim[sim.index("--max-in-flight") + 1] == "3"
    assert sim[sim.index("--extra-latency-ms") + 1] == "400.0"
    assert "--batch-cameras" in server and "--batch-cameras" in argv["edge"]
    plain = demo.child_argvs(parser.parse_args([]), eps, tmp_path, tmp_path / "z.json5", {}, {})
    assert "--policy-options" not in plain["server"]
    # what the report records: the steps asked for, else those of the policy's manifest
    shipped = json.loads(SHIPPED_POLICY.with_suffix(".json").read_text())
    assert demo.served_flow_steps(args) == 5
    assert demo.served_flow_steps(parser.parse_args([])) == shipped["config"]["flow_steps"]
    assert "--batch-cameras" not in plain["server"] + plain["edge"]


@pytest.mark.skipif(not SHIPPED_POLICY.exists(), reason="no shipped policy in server/zoo")
def test_the_report_records_the_weights_of_the_policy_served(tmp_path):
    """The zoo's path holds another policy after a retrain: the demo's JSON names the
    weights by the hash the server checks them against, and says None (with a warning)
    for a path without a readable sidecar rather than guessing."""
    import argparse
    import shutil

    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    shipped = json.loads(SHIPPED_POLICY.with_suffix(".json").read_text())
    assert demo.served_policy_weights(parser.parse_args([])) == shipped["weights_hash"]
    other = tmp_path / "other.safetensors"
    shutil.copy(SHIPPED_POLICY, other)
    side = dict(shipped, weights_hash="0" * 64)
    other.with_suffix(".json").write_text(json.dumps(side))
    assert demo.served_policy_weights(parser.parse_args(["--policy-path", str(other)])) == "0" * 64
    other.with_suffix(".json").unlink()
    assert demo.served_policy_weights(parser.parse_args(["--policy-path", str(other)])) is None
