"""`sparc bench soak`: the daemons streaming for minutes through a faulty relay.

    sparc bench soak --minutes 10                       # h264, the default faults
    sparc bench soak --seconds 45 --codec jpeg --faults drop=0.05,corrupt=0.01
    sparc bench soak --minutes 10 --faults none         # the same on a clean relay

The sim, the edge, the server and a `sparc relay` between the robot side and the
server, started as `sparc bench link` starts them (:func:`link_bench.relayed_group`);
the relay injects ``--faults`` (drop, duplicate, reorder, corrupt, delay, jitter:
:class:`sparc_stream.faults.FaultConfig`) in both directions for the whole run. The
sim runs Lift (``--task``) in real time, three cameras at the control rate, one
episode after another (seeds from ``--seed``, more than can run), until the soak
has streamed ``--minutes`` (or ``--seconds``) from its first observation; then
it stops the sim (SIGTERM: it ends the episode it is in and writes its results)
and the others.

Every ``--sample-s`` it records each process's RSS (``VmRSS`` of
``/proc/<pid>/status``) and whether it is alive, the daemons' telemetry counters
(observations, chunks, stalls, frames sent, received and decoded, refreshes,
drops by reason, rejected and undecodable frames) and the relay's (``relay.json``,
which it rewrites every sample period: what it dropped, corrupted, duplicated,
held and forwarded). A daemon that exits ends the soak at once, recorded with its
exit code and log tail, and the command exits 1.

At the end ``OUT/soak.json`` holds the summary (:func:`summarize`) and the
samples, ``OUT/soak.csv`` the samples and ``OUT/soak.png`` RSS, throughput and
observation-to-action latency over time; the children's logs are in ``OUT/logs``.
The RSS slope of each process is a least-squares fit in MiB per minute over the
second half of the streaming time (past the warm-up) and over all of it. The
latency of each sample interval comes from the sim's per-chunk records, matched to
the interval by the sim's chunk counter; a stall interval with no fault injected by
the relay in it or the intervals beside it, stalls at an episode's start (before
its first chunk, every episode has some) set aside, is counted as unexplained.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import itertools
import json
import logging
import math
import pathlib
import sys
import time
from typing import Any

import numpy as np

from sparc_stream import demo, link_bench
from sparc_stream.config import ConfigError
from sparc_stream.faults import FaultConfig
from sparc_stream.procs import Child, Group, sigterm_interrupts

log = logging.getLogger(__name__)

DEFAULT_CODEC = "h264"
DEFAULT_FAULTS = "drop=0.02,reorder=0.02,duplicate=0.01,corrupt=0.005,delay_ms=20,jitter_ms=10"
PROCESSES = ("sim", "edge", "server", "relay")
INJECTED = ("dropped", "corrupted", "duplicated", "held", "overflow")  # relay actions: faults
PROGRESS_EVERY_S = 30.0
SETTLE_S = 1.5  # a little over the daemons' telemetry period: their last counters arrive
EXIT_FAILED = demo.EXIT_FAILED

SAMPLE_FIELDS = (
    "t_s", "streaming",
    *(f"{what}_{p}" for p in PROCESSES for what in ("rss_mib", "alive")),
    "observations", "chunks", "stalls", "episodes", "successes", "obs_timeouts",
    "frames_sent", "frame_bytes_sent", "frames_received", "frames_decoded",
    "observations_complete", "refreshes_requested", "refreshes_served", "refresh_frames",
    "resumed", "daemon_drops", "rejected", "decode_errors", "relay_injected",
    "relay_up_bytes", "interval_stalls", "interval_start_stalls", "interval_injected",
    "interval_latency_n", "interval_latency_p50_ms", "interval_latency_p95_ms")


def add_arguments(p: argparse.ArgumentParser) -> None:
    how_long = p.add_mutually_exclusive_group()
    how_long.add_argument("--minutes", type=float, default=None,
                          help="minutes to stream, from the first observation (default 10)")
    how_long.add_argument("--seconds", type=float, default=None,
                          help="or seconds to stream (short checks)")
    p.add_argument("--codec", default=DEFAULT_CODEC, metavar="NAME[:K=V,...]",
                   help="codec setting as `sparc bench link` takes it (none = raw frames; "
                        f"learned models by weights=ZOO_NAME); default {DEFAULT_CODEC}")
    p.add_argument("--faults", default=DEFAULT_FAULTS, metavar="NAME=VALUE,...",
                   help="what the relay injects, comma-separated, of "
                        f"{', '.join(_fault_names())} (kinds as obs+frame+...); none: a "
                        f"clean relay; default {DEFAULT_FAULTS}")
    p.add_argument("--fault-directions", nargs="+", choices=("up", "down"),
                   default=["up", "down"],
                   help="up: obs and frames to the server; down: actions and control")
    p.add_argument("--sample-s", type=float, default=5.0,
                   help="seconds between samples (and between the relay's stats)")
    p.add_argument("--task", default="lift", help="task to run (lift, stack, pickplacecan)")
    p.add_argument("--seed", type=int, default=demo.DEFAULT_SEED,
                   help="episode i uses seed SEED + i; the relay's faults are seeded with it")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench_soak"),
                   help="soak.json, soak.csv, soak.png and logs/ here")
    demo.add_realtime_arguments(p)
    demo.add_daemon_arguments(p)
    demo.add_supervision_arguments(p)


# ------------------------------------------------------------------ faults


def _fault_names() -> list[str]:
    return [f.name for f in dataclasses.fields(FaultConfig) if f.name != "seed"]


def parse_faults(spec: str, seed: int) -> FaultConfig:
    """``drop=0.02,reorder=0.02,kinds=obs+frame`` (or ``none``) as a validated FaultConfig."""
    values: dict[str, Any] = {}
    if spec.strip().lower() not in ("", "none", "off"):
        names = _fault_names()
        for item in spec.split(","):
            key, sep, value = item.strip().partition("=")
            key = key.strip().replace("-", "_")
            if not sep or key not in names:
                raise ConfigError(f"--faults {spec!r}: {item!r} is not NAME=VALUE with NAME of "
                                  f"{names}")
            if key == "kinds":
                values[key] = tuple(k for k in value.split("+") if k)
                continue
            try:
                values[key] = float(value)
            except ValueError as e:
                raise ConfigError(f"--faults {spec!r}: {key}={value!r} is not a number") from e
    cfg = FaultConfig(seed=seed, **values)
    try:
        cfg.validate()
    except ConfigError as e:
        raise ConfigError(f"--faults {spec!r}: {e}") from e
    return cfg


def relay_fault_argv(faults: FaultConfig, directions: list[str]) -> list[str]:
    """The relay's flags for ``faults`` (its --seed comes with the relay's base argv)."""
    argv = []
    for name in ("drop", "duplicate", "reorder", "corrupt", "delay_ms", "jitter_ms", "hold_ms"):
        argv += [f"--{name.replace('_', '-')}", f"{getattr(faults, name):g}"]
    return [*argv, "--kinds", *faults.kinds, "--fault-directions", *directions]


def fault_summary(faults: FaultConfig) -> str:
    if not faults.active():
        return "none"
    parts = [f"{n}={getattr(faults, n):g}" for n in
             ("drop", "duplicate", "reorder", "corrupt", "delay_ms", "jitter_ms")
             if getattr(faults, n)]
    return ",".join(parts) + f" on {'+'.join(faults.kinds)}"


# ------------------------------------------------------------------ sampling


def rss_mib(pid: int | None) -> float | None:
    """The resident set of process ``pid`` in MiB; None when it is gone (or a zombie)."""
    if pid is None:
        return None
    try:
        text = pathlib.Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0  # kB
    return None


def relay_injected(counters: dict[str, int]) -> dict[str, int]:
    """The relay's fault counters (``up.dropped.frame``, ...), without what it forwarded."""
    return {k: v for k, v in sorted(counters.items())
            if k.count(".") == 2 and k.split(".")[1] in INJECTED}


DAEMON_COUNTS = ("dropped.", "rejected.", "decode_errors.", "gaps.", "gap_frames.", "refused.",
                 "obs_timeouts", "actions_stale", "encode_errors.", "policy_errors.")


def daemon_counts(counters: dict[str, int]) -> dict[str, int]:
    """What a daemon dropped, refused or could not decode, by reason."""
    return {k: v for k, v in sorted(counters.items()) if k.startswith(DAEMON_COUNTS)}


def take_sample(t_s: float, streaming: bool, children: dict[str, Child],
                telemetry: dict[str, dict], relay: dict[str, int]) -> dict[str, Any]:
    sim, edge, server = (link_bench.counters_of(telemetry, r) for r in ("sim", "edge", "server"))
    s: dict[str, Any] = {"t_s": round(t_s, 2), "streaming": streaming}
    for name in PROCESSES:
        child = children[name]
        alive = child.running()
        rss = rss_mib(child.pid) if alive else None
        s[f"rss_mib_{name}"] = None if rss is None else round(rss, 2)
        s[f"alive_{name}"] = alive
    s.update(
        observations=sim.get("observations", 0), chunks=sim.get("chunks", 0),
        stalls=sim.get("stalls", 0), episodes=sim.get("episodes", 0),
        successes=sim.get("successes", 0), obs_timeouts=sim.get("obs_timeouts", 0),
        frames_sent=edge.get("sent.frame", 0), frame_bytes_sent=edge.get("sent_bytes.frame", 0),
        frames_received=server.get("received.frame", 0),
        frames_decoded=link_bench.sum_of(server, "decoded."),
        observations_complete=server.get("observations_complete", 0),
        refreshes_requested=link_bench.sum_of(server, "refresh_requested."),
        refreshes_served=link_bench.sum_of(edge, "refresh_served."),
        refresh_frames=link_bench.sum_of(edge, "refresh_frames."),
        resumed=link_bench.sum_of(server, "resumed."),
        daemon_drops=sum(link_bench.sum_of(c, "dropped.") for c in (sim, edge, server)),
        rejected=sum(c.get("rejected", 0) for c in (sim, edge, server)),
        decode_errors=link_bench.sum_of(server, "decode_errors."),
        relay_injected=sum(relay_injected(relay).values()),
        relay_up_bytes=link_bench.sum_of(relay, "up.bytes."))
    s["drops"] = {f"{role}.{k}": v for role, c in (("sim", sim), ("edge", edge),
                                                    ("server", server))
                  for k, v in daemon_counts(c).items()}
    return s


class Soak:
    """Watches the children from their start (``demo.supervise`` calls :meth:`watch`):
    samples them, ends the sim after the soak's duration, notes any that exits."""

    def __init__(self, args, workdir: pathlib.Path) -> None:
        self.args, self.workdir = args, workdir
        self.samples: list[dict[str, Any]] = []
        self.exits: list[dict[str, Any]] = []  # children that exited unasked
        self.stream_start: float | None = None  # seconds after the start
        self.stream_end: float | None = None
        self.observer = None  # demo_capture.Observer, from the start of watch()
        self.t0 = time.monotonic()

    def _relay_counters(self) -> dict[str, int]:
        path = self.workdir / "relay.json"
        try:
            return json.loads(path.read_text())["counters"]
        except FileNotFoundError:
            return {}  # not written yet: the relay writes it every sample period

    def _exited(self, children: dict[str, Child], asked: set[str]) -> bool:
        t = time.monotonic() - self.t0
        known = {e["process"] for e in self.exits}
        for name, child in children.items():
            code = child.poll()
            if code is not None and name not in asked and name not in known:
                self.exits.append({"process": name, "code": code, "t_s": round(t, 1),
                                   "log": str(child.log_path), "tail": child.tail(20)})
                print(f"  {name} exited with code {code} after {t:.0f} s; see "
                      f"{child.log_path}", flush=True)
        return bool(self.exits)

    def sample(self, children: dict[str, Child], observer) -> dict[str, Any]:
        t = time.monotonic() - self.t0
        streaming = self.stream_start is not None and self.stream_end is None
        s = take_sample(t, streaming, children, observer.telemetry(), self._relay_counters())
        self.samples.append(s)
        return s

    def watch(self, group: Group, observer) -> None:
        args = self.args
        children = {c.name: c for c in group.children}
        sim = children["sim"]
        self.observer, self.t0 = observer, time.monotonic()
        limit = args.timeout or (args.startup_timeout + args.duration_s + args.stop_timeout + 120)
        next_sample = next_progress = 0.0
        deadline = stop_asked = None
        while True:
            t = time.monotonic() - self.t0
            if self._exited(children, {"sim"} if stop_asked is not None else set()):
                self.sample(children, observer)
                return
            if self.stream_start is None and link_bench.counters_of(
                    observer.telemetry(), "sim").get("observations", 0) > 0:
                self.stream_start, deadline = t, t + args.duration_s
                print(f"  streaming after {t:.0f} s of start-up; soaking for "
                      f"{args.duration_s:g} s", flush=True)
            if t >= next_sample:
                s = self.sample(children, observer)
                while next_sample <= t:  # a late loop takes one sample, not a burst
                    next_sample += args.sample_s
                if self.stream_start is not None and t >= next_progress:
                    self._progress(s)
                    next_progress = t + PROGRESS_EVERY_S
            if deadline is not None and stop_asked is None and t >= deadline:
                self.stream_end, stop_asked = t, t
                sim.terminate()  # it ends the step it is in and writes its results
            if stop_asked is not None and sim.poll() is not None:
                self._settle(children)
                self.sample(children, observer)
                return
            if self.stream_start is None and t > args.startup_timeout + 60:
                raise TimeoutError(f"the sim sent no observation within {t:.0f} s")
            if stop_asked is not None and t - stop_asked > args.stop_timeout + 30:
                raise TimeoutError(f"the sim did not stop within {t - stop_asked:.0f} s of "
                                   "SIGTERM")
            if t > limit:
                raise TimeoutError(f"the soak is not done after {t:.0f} s (--timeout)")
            time.sleep(0.25)

    def _settle(self, children: dict[str, Child]) -> None:
        end = time.monotonic() + SETTLE_S
        while time.monotonic() < end and not self._exited(children, {"sim"}):
            time.sleep(0.1)

    def _progress(self, s: dict[str, Any]) -> None:
        prev = next((p for p in reversed(self.samples[:-1])
                     if p["t_s"] <= s["t_s"] - PROGRESS_EVERY_S + 0.5), self.samples[0])
        dt = max(1e-9, s["t_s"] - prev["t_s"])
        rss = ", ".join(f"{p} {s[f'rss_mib_{p}']:.0f}" for p in PROCESSES
                        if s[f"rss_mib_{p}"] is not None)
        print(f"  {(s['t_s'] - self.stream_start) / 60:5.1f} min: "
              f"{(s['observations'] - prev['observations']) / dt:.1f} obs/s, "
              f"{(s['frames_decoded'] - prev['frames_decoded']) / dt:.1f} frames/s decoded, "
              f"RSS MiB {rss}; stalls {s['stalls']}, episodes {s['episodes']}, injected "
              f"{s['relay_injected']}, refreshes {s['refreshes_requested']}", flush=True)


# ------------------------------------------------------------------ the figures


def slope_per_minute(t_s: list[float], values: list[float | None]) -> float | None:
    """Least-squares slope of ``values`` against ``t_s`` (seconds), per minute; None with
    fewer than two points (a None value is left out)."""
    pts = [(t, v) for t, v in zip(t_s, values, strict=True) if v is not None]
    if len(pts) < 2 or len({t for t, _ in pts}) < 2:
        return None
    t, v = np.array(pts, dtype=np.float64).T
    return float(np.polyfit(t / 60.0, v, 1)[0])


def latency_percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"n": 0, "p50": None, "p95": None, "p99": None, "max": None, "mean": None}
    a = np.asarray(values, dtype=np.float64)
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"n": int(a.size), "p50": float(p50), "p95": float(p95), "p99": float(p99),
            "max": float(a.max()), "mean": float(a.mean())}


def fill_intervals(samples: list[dict[str, Any]], records: list[dict],
                   episodes: list[dict]) -> None:
    """Per sample, what happened since the one before: stalls (those at episode starts
    apart), faults injected, and the latency of the chunks that arrived (the sim's records
    ``chunks`` counter in order)."""
    prev = {"chunks": 0, "stalls": 0, "relay_injected": 0, "started": 0}
    for s in samples:
        started = s["episodes"] + 1 if s["observations"] > 0 else 0  # episodes begun by then
        lo, hi = min(prev["chunks"], len(records)), min(s["chunks"], len(records))
        e2e = latency_percentiles([r["e2e_ms"] for r in records[lo:hi]])
        s["interval_stalls"] = max(0, s["stalls"] - prev["stalls"])
        s["interval_start_stalls"] = sum(e.get("stalls_before_first_chunk", 0)
                                         for e in episodes[prev["started"]:started])
        s["interval_injected"] = max(0, s["relay_injected"] - prev["relay_injected"])
        s["interval_latency_n"] = e2e["n"]
        s["interval_latency_p50_ms"] = _round(e2e["p50"])
        s["interval_latency_p95_ms"] = _round(e2e["p95"])
        prev = {"chunks": s["chunks"], "stalls": s["stalls"],
                "relay_injected": s["relay_injected"], "started": started}


def _round(v: float | None, nd: int = 1) -> float | None:
    return None if v is None else round(v, nd)


def stall_intervals(samples: list[dict[str, Any]]) -> dict[str, int]:
    """Intervals with stalls beyond those at episode starts, and how many of them had no
    fault injected in them or next to them (the relay's counters lag up to a period)."""
    out = {"intervals": 0, "with_stalls": 0, "unexplained": 0, "unexplained_stalls": 0}
    for i, s in enumerate(samples):
        if not s["streaming"] and not s["interval_stalls"]:
            continue
        out["intervals"] += 1
        extra = s["interval_stalls"] - s["interval_start_stalls"]
        if extra <= 0:
            continue
        out["with_stalls"] += 1
        near = samples[max(0, i - 1):i + 2]
        if not any(n["interval_injected"] for n in near):
            out["unexplained"] += 1
            out["unexplained_stalls"] += extra
    return out


RATES = (("observations_per_s", "observations"), ("chunks_per_s", "chunks"),
         ("frames_sent_per_s", "frames_sent"), ("frames_decoded_per_s", "frames_decoded"),
         ("frame_bytes_sent_per_s", "frame_bytes_sent"), ("link_up_bytes_per_s", "relay_up_bytes"))


def summarize(samples: list[dict[str, Any]], records: list[dict],
              episodes: list[dict]) -> dict[str, Any]:
    """RSS slopes, throughput, latency and stalls of a soak's samples (``fill_intervals``
    done) and the sim's records and episodes (empty if it wrote none)."""
    streaming = [s for s in samples if s["streaming"]]
    out: dict[str, Any] = {"samples": len(samples), "streaming_samples": len(streaming)}
    if not streaming:
        return {**out, "streamed_s": 0.0, "rss": {}, "throughput": {}, "stalls": {},
                "obs_to_action_ms": latency_percentiles([]), "episodes": {}}
    first, last = streaming[0], streaming[-1]
    span = last["t_s"] - first["t_s"]
    half = first["t_s"] + span / 2
    t = [s["t_s"] for s in streaming]
    rss = {}
    for p in PROCESSES:
        v = [s[f"rss_mib_{p}"] for s in streaming]
        late = [(s["t_s"], s[f"rss_mib_{p}"]) for s in streaming if s["t_s"] >= half]
        known = [x for x in v if x is not None]
        rss[p] = {"first_mib": known[0] if known else None,
                  "last_mib": known[-1] if known else None,
                  "max_mib": max(known) if known else None,
                  "slope_mib_per_min_second_half": _round(
                      slope_per_minute([a for a, _ in late], [b for _, b in late]), 3),
                  "slope_mib_per_min_whole": _round(slope_per_minute(t, v), 3)}
    throughput = {name: (round((last[key] - first[key]) / span, 2) if span > 0 else None)
                  for name, key in RATES}
    done = [e for e in episodes if not e.get("interrupted")]
    stalls_total = sum(e["stalls"] for e in episodes) if episodes else last["stalls"]
    at_start = sum(e.get("stalls_before_first_chunk", 0) for e in episodes)
    return {**out, "streamed_s": round(span, 1), "rss": rss, "throughput": throughput,
            "obs_to_action_ms": latency_percentiles([r["e2e_ms"] for r in records]),
            "roundtrip_ms": latency_percentiles([r["roundtrip_ms"] for r in records]),
            "stalls": {"total": stalls_total, "at_episode_start": at_start,
                       "elsewhere": stalls_total - at_start,
                       "steps": sum(e["steps"] for e in episodes),
                       **stall_intervals(samples)},
            "episodes": {"finished": len(done), "successes": sum(bool(e["success"])
                                                                 for e in done),
                         "interrupted": len(episodes) - len(done)}}


def counts(telemetry: dict[str, dict], relay: dict[str, int]) -> dict[str, Any]:
    """The final refresh and drop counts: injected by the relay vs counted by the daemons."""
    of = {r: link_bench.counters_of(telemetry, r) for r in ("sim", "edge", "server")}
    injected = relay_injected(relay)
    by_action = {a: sum(v for k, v in injected.items() if k.split(".")[1] == a)
                 for a in INJECTED}
    return {
        "refreshes": {"requested_by_server": link_bench.sum_of(of["server"], "refresh_requested."),
                      "requests_seen_by_edge": link_bench.sum_of(of["edge"], "refresh_requested."),
                      "served_by_edge": link_bench.sum_of(of["edge"], "refresh_served."),
                      "refresh_frames_sent": link_bench.sum_of(of["edge"], "refresh_frames."),
                      "streams_resumed": link_bench.sum_of(of["server"], "resumed.")},
        "injected_by_relay": {"total": sum(by_action.values()), **by_action,
                              "by_kind": injected,
                              "reordered": link_bench.sum_of(relay, "up.reordered.")
                              + link_bench.sum_of(relay, "down.reordered.")},
        "counted_by_daemons": {r: daemon_counts(c) for r, c in of.items()},
        "frames": {"sent_by_edge": of["edge"].get("sent.frame", 0),
                   "received_by_server": of["server"].get("received.frame", 0),
                   "decoded_by_server": link_bench.sum_of(of["server"], "decoded."),
                   "observations_complete": of["server"].get("observations_complete", 0)},
    }


# ------------------------------------------------------------------ outputs


def plot(samples: list[dict[str, Any]], stream_start: float, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [(s["t_s"] - stream_start) / 60 for s in samples]
    fig, (mem, rate, lat) = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for p in PROCESSES:
        # Against its RSS at the first observation: the drift shows, whatever the size.
        base = next((s[f"rss_mib_{p}"] for s in samples
                     if s["streaming"] and s[f"rss_mib_{p}"] is not None), None)
        if base is None:
            continue
        mem.plot(t, [s[f"rss_mib_{p}"] - base if s[f"rss_mib_{p}"] is not None else math.nan
                     for s in samples], ".-", label=f"{p} ({base:.0f} MiB at 0)")
    mem.set_ylabel("RSS change (MiB)")
    drift = [line.get_ydata()[i] for line in mem.get_lines()
             for i, smp in enumerate(samples) if smp["streaming"]]
    drift = [d for d in drift if not math.isnan(d)]
    if drift:  # the streaming part fills the panel; the start-up runs off its foot
        lo, hi = min(drift), max(drift)
        pad = max(5.0, 0.2 * (hi - lo))
        mem.set_ylim(lo - pad, hi + pad)
    mem.legend(fontsize=8)
    pairs = list(itertools.pairwise(samples))
    for key, label in (("observations", "observations/s"), ("frames_decoded", "frames decoded/s"),
                       ("relay_injected", "faults injected/s")):
        rate.plot(t[1:], [(b[key] - a[key]) / max(1e-9, b["t_s"] - a["t_s"]) for a, b in pairs],
                  ".-", label=label)
    rate.set_ylabel("per second")
    rate.legend(fontsize=8)
    for key, label in (("interval_latency_p50_ms", "p50"), ("interval_latency_p95_ms", "p95")):
        lat.plot(t, [s[key] if s[key] is not None else math.nan for s in samples], ".-",
                 label=f"observation -> action {label}")
    stalls = [(x, s["interval_stalls"] - s["interval_start_stalls"])
              for x, s in zip(t, samples, strict=True)
              if s["interval_stalls"] > s["interval_start_stalls"]]
    if stalls:
        ax = lat.twinx()
        ax.bar([x for x, _ in stalls], [n for _, n in stalls], width=0.02, color="C3",
               alpha=0.4)
        ax.set_ylabel("stalls (not at episode start)", color="C3")
    lat.set_ylabel("ms")
    lat.set_xlabel("minutes since the first observation")
    lat.legend(fontsize=8, loc="upper left")
    for ax in (mem, rate, lat):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(out: pathlib.Path, report: dict[str, Any]) -> None:
    samples = report["samples"]
    (out / "soak.json").write_text(json.dumps(report, indent=1) + "\n")
    with (out / "soak.csv").open("w", newline="") as f:
        table = csv.writer(f)
        table.writerow(SAMPLE_FIELDS)
        table.writerows([s.get(name) for name in SAMPLE_FIELDS] for s in samples)
    if samples and report["stream_start_s"] is not None:
        plot(samples, report["stream_start_s"], out / "soak.png")


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def by_reason(counted: dict[str, int], cameras: list[str]) -> dict[str, int]:
    """Counters summed over cameras (``dropped.stale.agentview`` -> ``dropped.stale``)."""
    out: dict[str, int] = {}
    for k, v in counted.items():
        key = ".".join(part for part in k.split(".") if part not in cameras)
        out[key] = out.get(key, 0) + v
    return out


def format_summary(report: dict[str, Any]) -> str:
    s, c = report["summary"], report["counts"]
    start, end = report.get("stream_start_s"), report.get("stream_end_s")
    streamed = end - start if start is not None and end is not None else s["streamed_s"]
    lines = [f"sparc bench soak: {streamed:.0f} s streamed ({s['streaming_samples']} "
             f"samples every {report['sample_s']:g} s), {report['task']}, codec "
             f"{report['codec']}, faults {report['faults']['summary']}", "",
             f"  {'process':<8}{'RSS first':>10}{'last':>8}{'max':>8}"
             f"{'slope 2nd half':>16}{'whole':>8}   MiB, MiB/min   exit"]
    exits = {e["process"]: e for e in report["exits"]}
    for p in PROCESSES:
        r = s["rss"].get(p, {})
        code = report["exit_codes"].get(p)
        state = (f"EXITED {exits[p]['code']} at {exits[p]['t_s']:.0f} s" if p in exits
                 else f"stopped ({code})")
        lines.append(f"  {p:<8}{_f(r.get('first_mib'), '.1f'):>10}{_f(r.get('last_mib'), '.1f'):>8}"
                     f"{_f(r.get('max_mib'), '.1f'):>8}"
                     f"{_f(r.get('slope_mib_per_min_second_half'), '+.3f'):>16}"
                     f"{_f(r.get('slope_mib_per_min_whole'), '+.3f'):>8}   {state}")
    tp, lat, st = s["throughput"], s["obs_to_action_ms"], s["stalls"]
    ep, ref, inj = s["episodes"], c["refreshes"], c["injected_by_relay"]
    lines += [
        "",
        f"  throughput   {_f(tp.get('observations_per_s'), '.2f')} obs/s, "
        f"{_f(tp.get('frames_sent_per_s'), '.1f')} frames/s sent, "
        f"{_f(tp.get('frames_decoded_per_s'), '.1f')} decoded, "
        f"{_f(tp.get('link_up_bytes_per_s'), '.0f')} B/s on the uplink",
        f"  latency      observation -> action p50 {_f(lat['p50'], '.0f')}, p95 "
        f"{_f(lat['p95'], '.0f')}, p99 {_f(lat['p99'], '.0f')}, max {_f(lat['max'], '.0f')} ms "
        f"over {lat['n']} chunks",
        f"  injected     {inj['total']} by the relay: {inj['dropped']} dropped, "
        f"{inj['corrupted']} corrupted, {inj['duplicated']} duplicated, {inj['held']} held "
        f"({inj['reordered']} reordered), {inj['overflow']} overflow",
        f"  refreshes    {ref['requested_by_server']} asked by the server, "
        f"{ref['served_by_edge']} served by the edge ({ref['refresh_frames_sent']} refresh "
        f"frames), {ref['streams_resumed']} streams resumed"]
    if any(c["counted_by_daemons"].values()):
        lines.append("  counted by the daemons (summed over cameras):")
    for role, counted in c["counted_by_daemons"].items():
        if counted:
            reasons = by_reason(counted, report.get("cameras", []))
            lines.append(f"    {role:<11}" + ", ".join(f"{k} {v}" for k, v in reasons.items()))
    if st:
        lines.append(
            f"  stalls       {st['total']} of {st['steps']} steps: {st['at_episode_start']} "
            f"before an episode's first chunk, {st['elsewhere']} elsewhere in "
            f"{st['with_stalls']} of {st['intervals']} intervals, {st['unexplained']} of them "
            f"({st['unexplained_stalls']} stalls) with no fault injected in or beside them")
    if ep:
        lines.append(f"  episodes     {ep['successes']}/{ep['finished']} successes "
                     f"(+{ep['interrupted']} cut short by the end)")
    lines.append("  daemon exits " + ("none" if not report["exits"] else "; ".join(
        f"{e['process']} exited with code {e['code']} at {e['t_s']:.0f} s"
        for e in report["exits"])))
    return "\n".join(lines)


# ------------------------------------------------------------------ running


def _resolve(args) -> FaultConfig:
    if args.seconds is not None:
        args.duration_s = args.seconds
    else:
        args.duration_s = 60.0 * (10.0 if args.minutes is None else args.minutes)
    if not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise ConfigError("--minutes and --seconds must be positive")
    if not (math.isfinite(args.sample_s) and args.sample_s > 0):
        raise ConfigError(f"--sample-s {args.sample_s} must be positive")
    if not args.control_freq > 0:
        raise ConfigError(f"--control-freq {args.control_freq} must be positive")
    name, options, _ = link_bench.daemon_codec(args.codec)
    demo.split_codec_options(name, options)
    return parse_faults(args.faults, args.seed)


def run(args) -> int:
    """The soak; a bad option raises ConfigError (`sparc` prints it and exits 2)."""
    faults = _resolve(args)
    if not log.isEnabledFor(logging.DEBUG):
        for name in ("sparc_stream.procs", "sparc_stream.session"):
            logging.getLogger(name).setLevel(logging.WARNING)
    workdir = args.out / "logs"
    workdir.mkdir(parents=True, exist_ok=True)
    for stale in ("sim.json", "relay.json"):
        (workdir / stale).unlink(missing_ok=True)
    codec, options, weights = link_bench.daemon_codec(args.codec)
    edge_opts, server_opts = demo.split_codec_options(codec, options)
    args.episodes = int(args.duration_s) + 16  # one a second: more than can run
    ns = link_bench.daemon_namespace(args, "realtime", codec, weights)
    group, observer_cfg = link_bench.relayed_group(
        ns, workdir, edge_opts, server_opts, relay_fault_argv(faults, args.fault_directions),
        stats_period_s=args.sample_s)
    soak = Soak(args, workdir)
    print(f"sparc bench soak: {args.duration_s:g} s of {args.task} in real time at "
          f"{args.control_freq:g} Hz, codec {args.codec}, faults {fault_summary(faults)} "
          f"({' and '.join(args.fault_directions)}); {args.out}", flush=True)
    failure, code = None, 0
    try:
        with sigterm_interrupts():
            demo.supervise(ns, group, observer_cfg, workdir, watch=soak.watch)
    except TimeoutError as e:
        failure, code = str(e), EXIT_FAILED
    except KeyboardInterrupt:
        failure, code = "interrupted", demo.EXIT_INTERRUPTED
    report = _report(args, faults, soak, group, workdir, failure)
    write_outputs(args.out, report)
    print()
    print(format_summary(report))
    print(f"wrote {args.out}/soak.json, .csv, .png; logs in {workdir}")
    if failure is not None:
        print(f"sparc bench soak failed: {failure}; every child stopped", file=sys.stderr)
        return code
    if soak.exits:
        print("sparc bench soak failed: a daemon exited during the soak", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _report(args, faults: FaultConfig, soak: Soak, group: Group, workdir: pathlib.Path,
            failure: str | None) -> dict[str, Any]:
    sim_file, relay_file = workdir / "sim.json", workdir / "relay.json"
    sim = json.loads(sim_file.read_text()) if sim_file.exists() else {}
    relay = json.loads(relay_file.read_text())["counters"] if relay_file.exists() else {}
    records, episodes = sim.get("observations", []), sim.get("episodes", [])
    fill_intervals(soak.samples, records, episodes)
    observer = soak.observer  # closed by now; what it heard stays
    telemetry = observer.telemetry() if observer is not None else {}
    return {"argv": [pathlib.Path(sys.argv[0]).name, *sys.argv[1:]], "task": args.task,
            "codec": args.codec, "codec_info": observer.codec_info() if observer else {},
            "faults": {"summary": fault_summary(faults), **dataclasses.asdict(faults),
                       "directions": list(args.fault_directions)},
            "cameras": list(sim.get("cameras") or (observer.cameras if observer else ())),
            "control_freq": args.control_freq, "duration_s": args.duration_s,
            "sample_s": args.sample_s, "stream_start_s": soak.stream_start,
            "stream_end_s": soak.stream_end, "failure": failure,
            "ok": failure is None and not soak.exits, "exits": soak.exits,
            "exit_codes": {c.name: c.poll() for c in group.children},
            "summary": summarize(soak.samples, records, episodes),
            "counts": counts(telemetry, relay), "telemetry": telemetry,
            "workdir": str(workdir), "samples": soak.samples}
