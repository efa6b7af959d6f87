"""`sparc bench link`: the real daemons over an emulated constrained uplink.

    sparc bench link --quick                                 # 4 codecs at 1 Mbit/s, 100 ms
    sparc bench link --codec none --codec jpeg --codec h264 \\
        --codec sparc:weights=perceptual-temporal-q1 --bandwidth-mbit 0.25 1 5 \\
        --delay-ms 20 100 --loss-pct 0 2 --episodes 10 --out runs/bench_link
    sparc bench link --codec jpeg --bandwidth-mbit 0.1 5 --bisect   # thinnest uplink

The robot side (sim + edge, as `sparc demo` starts them) and the server meet only
through a `sparc relay` child: the sim and the edge connect to its edge-side
session, the server to its server-side one (scouting off, so nothing else links
them). The relay is the link: each direction gets the one-way ``--delay-ms``
(+ ``--jitter-ms``) and ``--loss-pct`` message loss, and the uplink the rate
``--bandwidth-mbit`` with a tail-drop queue of ``--queue-ms`` of that rate
(:class:`sparc_stream.faults.RateLimit`), so a stream that does not fit queues,
then loses frames at the queue bound; nothing blocks and nothing crashes. With
``--shaper tbf`` the server runs in a network namespace and the kernel's ``tc
tbf`` on a veth pair shapes the rate instead (delay and loss stay in the relay:
``netem`` is often missing); every cell names the shaper it ran on.

A cell is one (codec, run mode, uplink rate, delay, loss): ``--episodes`` seeds
from ``--seed`` in real time (the 20 Hz wall clock, the async action queue).
With ``--reference`` (default) every codec also gets a lockstep cell on an
unshaped relay, the success that real time is measured against. Each finished
cell is written at once to ``OUT/cells/<codec>/<cell>.json`` with the key it was
measured with; a cell already there with the same key is kept, so an interrupted
run resumes. At the end the cells are gathered into ``OUT/link.json`` (one row per
cell: success counts, seeds, observation-to-action percentiles, stalls, bytes and
frames on the link, drops; and per codec, delay and loss the thinnest uplink
whose real-time success stays within ``--within-points`` of lockstep),
``OUT/link.csv`` and ``OUT/link.png`` (success and p50 latency against the
uplink rate, one line per codec). ``--bisect`` then measures more rates
between the thinnest passing and the widest failing one (geometric midpoints).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import logging
import math
import os
import pathlib
import re
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any

from server import flow_steps_key
from sparc_stream import demo, demo_report, netns
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import SimConfig
from sparc_stream.procs import Child, ChildFailed, Group, sigterm_interrupts
from sparc_stream.session import ZenohConfig, loopback

log = logging.getLogger(__name__)

SHAPERS = ("relay", "tbf")
QUICK = {"episodes": 3, "codec": ["none", "jpeg", "h264", "sparc"],
         "bandwidth_mbit": [1.0], "delay_ms": [100.0], "loss_pct": [0.0]}
FULL = {"episodes": 10,
        "codec": ["none", "jpeg", "h264", "sparc", "sparc:weights=perceptual-temporal-q1"],
        "bandwidth_mbit": [0.25, 1.0, 5.0], "delay_ms": [20.0, 100.0], "loss_pct": [0.0, 2.0]}
SERVER_PORT_IN_NS = 7447  # the namespace is the server's alone: any port is free there


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true",
                   help=f"Lift, 3 episodes, codecs {' '.join(QUICK['codec'])} at 1 Mbit/s, "
                        "100 ms, no loss (each flag given still wins); ~5 min on 2 cores")
    p.add_argument("--codec", action="append", default=None, metavar="NAME[:K=V,...]",
                   help="codec setting, repeatable, as `sparc bench sweep` takes it (none = raw "
                        f"frames; learned models by weights=ZOO_NAME); default {FULL['codec']}")
    p.add_argument("--bandwidth-mbit", type=float, nargs="+", default=None, metavar="MBIT",
                   help=f"uplink rates in Mbit/s (default {FULL['bandwidth_mbit']})")
    p.add_argument("--delay-ms", type=float, nargs="+", default=None, metavar="MS",
                   help=f"one-way delays, each direction (default {FULL['delay_ms']})")
    p.add_argument("--loss-pct", type=float, nargs="+", default=None, metavar="PCT",
                   help="message loss in percent, each direction, on obs, frames, actions "
                        f"and control (default {FULL['loss_pct']})")
    p.add_argument("--jitter-ms", type=float, default=0.0,
                   help="plus a uniform [0, jitter) delay per message (can reorder them)")
    p.add_argument("--queue-ms", type=float, default=2000.0,
                   help="the uplink's queue bound, in time at its rate (2000 ms at 1 Mbit/s: "
                        "250 000 bytes, one raw observation of 3 cameras and some)")
    p.add_argument("--down-mbit", type=float, default=0.0,
                   help="downlink rate in Mbit/s (0: unlimited)")
    p.add_argument("--shaper", choices=SHAPERS, default="relay",
                   help="who limits the rate: the user-space relay (anywhere), or tc tbf on a "
                        "veth pair into a network namespace for the server (root)")
    p.add_argument("--reference", action=argparse.BooleanOptionalAction, default=True,
                   help="also measure every codec in lockstep on an unshaped relay")
    p.add_argument("--within-points", type=float, default=5.0,
                   help="real-time success within this many points of lockstep passes")
    p.add_argument("--bisect", action="store_true",
                   help="after the grid, bisect each codec's thinnest passing uplink rate")
    p.add_argument("--bisect-steps", type=int, default=3,
                   help="rates measured per codec, delay and loss by --bisect")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench_link"),
                   help="cells/, logs/ and link.json/.csv/.png here")
    p.add_argument("--gather-only", action="store_true",
                   help="measure nothing: gather the cells already in --out")
    demo.add_episode_arguments(p, None, f"{FULL['episodes']}, {QUICK['episodes']} with --quick")
    demo.add_realtime_arguments(p)
    demo.add_daemon_arguments(p)
    demo.add_supervision_arguments(p)


# ------------------------------------------------------------------ cells


@dataclass(frozen=True)
class Cell:
    codec: str
    run_mode: str  # realtime | lockstep
    bandwidth_mbit: float | None  # None: unlimited
    delay_ms: float
    loss_pct: float

    @property
    def name(self) -> str:
        bw = "unlimited" if self.bandwidth_mbit is None else f"{self.bandwidth_mbit:g}mbit"
        return f"{self.run_mode}_{bw}_{self.delay_ms:g}ms_{self.loss_pct:g}pct"

    def label(self) -> str:
        bw = ("unlimited" if self.bandwidth_mbit is None
              else f"{self.bandwidth_mbit:g} Mbit/s")
        return (f"{self.codec} {self.run_mode}, {bw}, {self.delay_ms:g} ms, "
                f"{self.loss_pct:g} % loss")


def slug(spec: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", spec).strip("_") or "none"


def cell_path(out: pathlib.Path, cell: Cell) -> pathlib.Path:
    return out / "cells" / slug(cell.codec) / f"{cell.name}.json"


def cell_key(args, cell: Cell) -> dict[str, Any]:
    """What a cell was measured with: one whose key differs is measured again."""
    return {**asdict(cell), "task": args.task, "seeds": seeds(args),
            "control_freq": args.control_freq, "aggregation": args.aggregation,
            "committed": args.committed, "policy_path": args.policy_path,
            "image_size": args.image_size, "threads": args.threads,
            "jitter_ms": args.jitter_ms if cell.run_mode == "realtime" else 0.0,
            "queue_ms": args.queue_ms, "down_mbit": args.down_mbit,
            "shaper": args.shaper if cell.bandwidth_mbit is not None else "relay",
            # only when not the default: cells measured before the option stay valid
            **({"max_in_flight": args.max_in_flight}
               if cell.run_mode == "realtime" and args.max_in_flight != 1 else {}),
            **({"guidance": args.guidance} if args.guidance != "none" else {}),
            # the steps the server samples with, asked for or its policy manifest's
            **flow_steps_key(demo.served_flow_steps(args)),
            **({"chunk_size_threshold": args.chunk_size_threshold}
               if args.chunk_size_threshold != SimConfig().chunk_size_threshold else {}),
            # cells measured before re-anchoring existed ran without it: measured again
            **({"reanchor": args.reanchor, "look_before_grip": args.look_before_grip}
               if cell.run_mode == "realtime" else {})}


def seeds(args) -> list[int]:
    return [args.seed + i for i in range(args.episodes)]


def grid(args) -> list[Cell]:
    cells = [Cell(c, "lockstep", None, 0.0, 0.0) for c in args.codec] if args.reference else []
    cells += [Cell(c, "realtime", bw, d, loss) for c in args.codec
              for d in args.delay_ms for loss in args.loss_pct for bw in args.bandwidth_mbit]
    return cells


def daemon_codec(spec: str) -> tuple[str, dict[str, str], str]:
    """A spec as the daemons take it: (codec, KEY=VALUE options, weights); none -> raw."""
    from codec.registry import available
    from codec.streams import CodecOptionError, parse_spec

    try:
        name, options = parse_spec(spec)
    except CodecOptionError as e:
        raise ConfigError(f"--codec {spec!r}: {e}") from e
    name = name or "raw"
    if name not in available():
        raise ConfigError(f"--codec {spec!r}: unknown codec {name!r} (of {available()})")
    weights = str(options.pop("weights", ""))
    return name, {k: str(v) for k, v in options.items()}, weights


def family(spec: str) -> str:
    from codec.streams import family as codec_family
    from codec.streams import parse_spec

    return codec_family(*parse_spec(spec))


# ------------------------------------------------------------------ one cell


def relay_argv(eps: dict[str, str], zconf: pathlib.Path, workdir: pathlib.Path, seed: int,
               stats_period_s: float = 5.0) -> list[str]:
    """The relay between the robot side (``eps["relay"]``, connected to the observer) and
    the server side (``eps["relay_server"]``), faultless; its stats in ``relay.json``."""
    return [*demo.BASE_ARGV, "relay", "--robot", demo.ROBOT,
            "--edge-listen", eps["relay"], "--edge-connect", eps["observer"],
            "--server-listen", eps["relay_server"],
            "--edge-zenoh-config", str(zconf), "--server-zenoh-config", str(zconf),
            "--stats-json", str(workdir / "relay.json"), "--stats-period-s", f"{stats_period_s:g}",
            "--seed", str(seed)]


def _cell_link_argv(cell: Cell, args, shaped_here: bool) -> list[str]:
    if cell.bandwidth_mbit is None:
        return []
    argv = ["--drop", f"{cell.loss_pct / 100:g}", "--delay-ms", f"{cell.delay_ms:g}",
            "--jitter-ms", f"{args.jitter_ms:g}",
            "--queue-bytes", str(queue_bytes(cell.bandwidth_mbit, args.queue_ms))]
    if shaped_here:
        argv += ["--up-kbit", f"{cell.bandwidth_mbit * 1e3:g}",
                 "--down-kbit", f"{args.down_mbit * 1e3:g}"]
    return argv


def queue_bytes(mbit: float, queue_ms: float) -> int:
    return max(1, int(mbit * 1e6 / 8 * queue_ms / 1e3))


def daemon_namespace(args, run_mode: str, codec: str, weights: str) -> argparse.Namespace:
    """The options `sparc demo`'s helpers read: ``args``' episodes, daemons and timeouts."""
    timeout = args.timeout or args.startup_timeout + 60.0 * args.episodes
    return argparse.Namespace(
        task=args.task, episodes=args.episodes, seed=args.seed, run_mode=run_mode,
        control_freq=args.control_freq, aggregation=args.aggregation, extra_latency_ms=0.0,
        extra_jitter_ms=0.0, committed=args.committed, max_in_flight=args.max_in_flight,
        guidance=args.guidance, flow_steps=args.flow_steps, hold_for_answer=False,
        batch_cameras=False,
        reanchor=args.reanchor, look_before_grip=args.look_before_grip,
        chunk_size_threshold=args.chunk_size_threshold,
        codec=codec, codec_weights=weights,
        policy_path=args.policy_path, image_size=args.image_size, threads=args.threads,
        rerun=None, startup_timeout=args.startup_timeout, timeout=timeout,
        stop_timeout=args.stop_timeout)


def relayed_group(ns: argparse.Namespace, workdir: pathlib.Path, edge_opts: dict,
                  server_opts: dict, relay_args: list[str], stats_period_s: float = 5.0,
                  link: netns.TbfLink | None = None) -> tuple[Group, ZenohConfig]:
    """The relay, the server, the edge and the sim of ``ns`` (not started), the robot side
    and the server meeting only through the relay (``relay_args``: its faults and rates);
    and the observer's Zenoh options (the robot side). With ``link`` the server runs in
    its network namespace, behind the veth pair."""
    zconf = demo.write_zenoh_config(workdir)
    eps = {role: loopback() for role in ("edge", "sim", "observer", "relay")}
    if link is not None:
        eps["relay_server"] = loopback(host=link.host_ip)
        eps["server"] = f"tcp/{link.ns_ip}:{SERVER_PORT_IN_NS}"
    else:
        eps["relay_server"], eps["server"] = loopback(), loopback()
    links = {"server": [eps["relay_server"]], "edge": [eps["observer"], eps["relay"]],
             "sim": [eps["observer"], eps["relay"], eps["edge"]]}
    argvs = demo.child_argvs(ns, eps, workdir, zconf, edge_opts, server_opts, links)
    argvs["relay"] = [*relay_argv(eps, zconf, workdir, ns.seed, stats_period_s), *relay_args]
    if link is not None:
        # Zenoh would hand large messages over in shared memory (both ends are on this
        # host) and bypass the veth pair: the server takes them by the network alone.
        argvs["server"] = link.wrap([*argvs["server"], "--no-shared-memory"])
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    group = Group(Child(name, argvs[name], workdir / f"{name}.log", env)
                  for name in ("relay", "server", "edge", "sim"))
    observer_cfg = ZenohConfig(mode="peer", listen=(eps["observer"],), zenoh_config=zconf,
                               gossip_scouting=False, scouting_delay_ms=0)
    return group, observer_cfg


def measure(args, cell: Cell) -> dict[str, Any]:
    """Run the four children for one cell; its record (``key`` excepted)."""
    codec, options, weights = daemon_codec(cell.codec)
    edge_opts, server_opts = demo.split_codec_options(codec, options)
    workdir = args.out / "logs" / slug(cell.codec) / cell.name
    workdir.mkdir(parents=True, exist_ok=True)
    for stale in ("sim.json", "relay.json"):
        (workdir / stale).unlink(missing_ok=True)
    ns = daemon_namespace(args, cell.run_mode, codec, weights)
    tbf = args.shaper == "tbf" and cell.bandwidth_mbit is not None
    t0 = time.perf_counter()
    with (netns.TbfLink(cell.bandwidth_mbit * 1e3,
                        queue_bytes(cell.bandwidth_mbit, args.queue_ms), args.down_mbit * 1e3)
          if tbf else contextlib.nullcontext()) as link:
        group, observer_cfg = relayed_group(ns, workdir, edge_opts, server_opts,
                                            _cell_link_argv(cell, args, shaped_here=not tbf),
                                            link=link)
        # A little longer than the daemons' telemetry period: their last counters arrive.
        observer = demo.supervise(ns, group, observer_cfg, workdir, settle_s=1.5)
        tbf_stats = link.stats() if link is not None else None
    wall = time.perf_counter() - t0
    relay_file = workdir / "relay.json"
    if not relay_file.exists():
        raise ChildFailed(f"the relay wrote no {relay_file}; see {workdir / 'relay.log'}")
    sim = json.loads((workdir / "sim.json").read_text())
    return cell_record(cell, args, sim, json.loads(relay_file.read_text()),
                       observer.telemetry(), observer.codec_info(), tbf_stats, wall, workdir)


# ------------------------------------------------------------------ figures of a cell


def counters_of(telemetry: dict[str, dict], role: str) -> dict[str, int]:
    """The last counters of the daemon ``role`` (server sources carry a host suffix)."""
    for source, t in telemetry.items():
        if source.split(":")[0] == role:
            return t["counters"]
    return {}


def sum_of(counters: dict[str, int], prefix: str) -> int:
    return sum(v for k, v in counters.items() if k.startswith(prefix))


def link_direction(counters: dict[str, int], timings: dict, direction: str,
                   seconds: float) -> dict[str, Any]:
    """What the relay put on (and lost from) one direction of the link."""
    by = {what: {k.split(".", 2)[2]: v for k, v in counters.items()
                 if k.startswith(f"{direction}.{what}.")}
          for what in ("forwarded", "bytes", "dropped", "overflow")}
    total = sum(by["bytes"].values())
    return {"bytes": total, "kbit_s": round(total * 8 / seconds / 1e3, 1) if seconds else None,
            "messages": by["forwarded"], "bytes_by_kind": by["bytes"], "lost": by["dropped"],
            "overflow": by["overflow"], "queue_ms": timings.get(f"{direction}.queue_ms")}


def cell_record(cell: Cell, args, sim: dict, relay: dict, telemetry: dict, codec_info: dict,
                tbf_stats: dict | None, wall: float, workdir: pathlib.Path) -> dict[str, Any]:
    cameras = tuple(sim.get("cameras", ()))
    s = demo_report.summarize(sim, cameras, args.image_size, args.image_size)
    episodes = sim["episodes"]
    seconds = sum(e["wall_s"] for e in episodes)
    counters, timings = relay["counters"], relay["timings"]
    up = link_direction(counters, timings, "up", seconds)
    down = link_direction(counters, timings, "down", seconds)
    edge, server = counters_of(telemetry, "edge"), counters_of(telemetry, "server")
    sent, received = edge.get("sent.frame", 0), server.get("received.frame", 0)
    frames = {"sent_by_edge": sent, "on_link": up["messages"].get("frame", 0),
              "received_by_server": received,
              "lost_on_link": up["lost"].get("frame", 0),
              "overflow_on_link": up["overflow"].get("frame", 0),
              # In tbf mode the kernel's queue and Zenoh's drop policy lose them unseen:
              # what the edge sent and the server never received, whoever lost it.
              "dropped_on_link": max(0, sent - received),
              "dropped_by_edge": sum_of(edge, "dropped."),
              "dropped_by_server": sum_of(server, "dropped."),
              "observations_complete": server.get("observations_complete", 0)}
    frames["dropped"] = (frames["dropped_on_link"] + frames["dropped_by_edge"]
                         + frames["dropped_by_server"])
    lat = s["latency_ms"]
    result = {
        "episodes": s["episodes"], "successes": s["successes"],
        "success_rate": s["success_rate"], "wilson95": s["wilson95"], "seeds": s["seeds"],
        "steps": s["steps"], "stalls": s["stalls"],
        "stalls_before_first_chunk": sum(e.get("stalls_before_first_chunk", 0)
                                         for e in episodes),
        "timeouts": s["timeouts"], "observations": s["observations"], "chunks": s["chunks"],
        "obs_to_action_ms": lat["end-to-end"],
        "roundtrip_ms": demo_report.percentiles([r["roundtrip_ms"]
                                                 for r in sim.get("observations", [])]),
        "latency_ms": lat, "bpp": s["bpp"], "wire_bytes_per_obs": s["wire_bytes_per_obs"],
        "episode_seconds": round(seconds, 2), "wall_s": round(wall, 1),
        "link": {"up": up, "down": down}, "frames": frames,
    }
    shaper = ("tbf" if tbf_stats is not None else "relay") if cell.bandwidth_mbit else "none"
    return {"cell": asdict(cell), "family": family(cell.codec), "task": args.task,
            "shaper": {"rate": shaper, "delay_loss": "relay", "tbf": tbf_stats,
                       "queue_bytes": (queue_bytes(cell.bandwidth_mbit, args.queue_ms)
                                       if cell.bandwidth_mbit else None),
                       "relay_rates": relay.get("rates", {})},
            "codec": {**codec_info, "spec": cell.codec}, "result": result,
            "relay": relay, "telemetry": telemetry, "workdir": str(workdir)}


# ------------------------------------------------------------------ gathering


def row(rec: dict[str, Any]) -> dict[str, Any]:
    c, r = rec["cell"], rec["result"]
    up, frames, e2e = r["link"]["up"], r["frames"], r["obs_to_action_ms"]
    queue = up.get("queue_ms") or {}
    return {"codec": c["codec"], "family": rec["family"], "run_mode": c["run_mode"],
            "bandwidth_mbit": c["bandwidth_mbit"], "delay_ms": c["delay_ms"],
            "loss_pct": c["loss_pct"], "shaper": rec["shaper"]["rate"],
            "episodes": r["episodes"], "successes": r["successes"],
            "success_rate": r["success_rate"], "wilson_lo": r["wilson95"][0],
            "wilson_hi": r["wilson95"][1], "seeds": " ".join(map(str, r["seeds"])),
            "obs_to_action_p50_ms": e2e["p50"], "obs_to_action_p95_ms": e2e["p95"],
            "answered": e2e["n"], "stalls": r["stalls"], "steps": r["steps"],
            "timeouts": r["timeouts"], "up_bytes": up["bytes"], "up_kbit_s": up["kbit_s"],
            "frames_sent": frames["sent_by_edge"], "frames_received": frames["received_by_server"],
            "frames_dropped": frames["dropped"], "frames_overflow": frames["overflow_on_link"],
            "frames_lost": frames["lost_on_link"], "queue_p95_ms": queue.get("p95"),
            "wall_s": r["wall_s"]}


ROW_FIELDS = ("codec", "family", "run_mode", "bandwidth_mbit", "delay_ms", "loss_pct", "shaper",
              "episodes", "successes", "success_rate", "wilson_lo", "wilson_hi", "seeds",
              "obs_to_action_p50_ms", "obs_to_action_p95_ms", "answered", "stalls", "steps",
              "timeouts", "up_bytes", "up_kbit_s", "frames_sent", "frames_received",
              "frames_dropped", "frames_overflow", "frames_lost", "queue_p95_ms", "wall_s")


def gather(out: pathlib.Path, cells: list[Cell]) -> list[dict[str, Any]]:
    """Rows of the cells measured so far (every cell file under --out when ``cells`` is
    empty), in the order given."""
    paths = ([cell_path(out, c) for c in cells] if cells
             else sorted((out / "cells").glob("*/*.json")))
    return [row(json.loads(p.read_text())) for p in paths if p.exists()]


def thinnest(rows: list[dict[str, Any]], within_points: float) -> list[dict[str, Any]]:
    """Per codec, delay and loss: the lowest measured uplink rate from which up every
    measured rate keeps real-time success within ``within_points`` of the codec's lockstep
    success (None: even the widest fails; the codec has no lockstep cell: no verdict)."""
    refs = {r["codec"]: r for r in rows if r["run_mode"] == "lockstep"}
    groups: dict[tuple, list] = {}
    for r in rows:
        if r["run_mode"] == "realtime" and r["bandwidth_mbit"] is not None:
            groups.setdefault((r["codec"], r["delay_ms"], r["loss_pct"]), []).append(r)
    out = []
    for (codec, delay, loss), rs in sorted(groups.items()):
        ref = refs.get(codec)
        rs = sorted(rs, key=lambda r: r["bandwidth_mbit"])
        entry = {"codec": codec, "delay_ms": delay, "loss_pct": loss,
                 "lockstep_success_rate": ref["success_rate"] if ref else None,
                 "rates": {r["bandwidth_mbit"]: r["success_rate"] for r in rs},
                 "thinnest_mbit": None, "widest_failing_mbit": None}
        if ref is not None:
            bar = ref["success_rate"] - within_points / 100 - 1e-9
            for r in reversed(rs):
                if r["success_rate"] < bar:
                    entry["widest_failing_mbit"] = r["bandwidth_mbit"]
                    break
                entry["thinnest_mbit"] = r["bandwidth_mbit"]
        out.append(entry)
    return out


def plot(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rt = [r for r in rows if r["run_mode"] == "realtime" and r["bandwidth_mbit"]]
    conditions = sorted({(r["delay_ms"], r["loss_pct"]) for r in rt})
    if not conditions:
        return
    refs = {r["codec"]: r for r in rows if r["run_mode"] == "lockstep"}
    codecs = list(dict.fromkeys(r["codec"] for r in rows))
    colors = {c: f"C{i % 10}" for i, c in enumerate(codecs)}
    fig, axes = plt.subplots(2, len(conditions), figsize=(5 * len(conditions), 7),
                             squeeze=False, sharex=True)
    for col, (delay, loss) in enumerate(conditions):
        ok, lat = axes[0][col], axes[1][col]
        for codec in codecs:
            pts = sorted((r for r in rt if r["codec"] == codec and r["delay_ms"] == delay
                          and r["loss_pct"] == loss), key=lambda r: r["bandwidth_mbit"])
            if not pts:
                continue
            x = [p["bandwidth_mbit"] for p in pts]
            ok.plot(x, [100 * p["success_rate"] for p in pts], "o-", color=colors[codec],
                    label=codec)
            if codec in refs:
                ok.axhline(100 * refs[codec]["success_rate"], color=colors[codec], ls="--",
                           lw=0.8)
            lat.plot(x, [p["obs_to_action_p50_ms"] or math.nan for p in pts], "o-",
                     color=colors[codec], label=codec)
        ok.set_title(f"{delay:g} ms one way, {loss:g} % loss")
        ok.set_ylabel("real-time success (%); dashed: lockstep")
        ok.set_ylim(-5, 105)
        lat.set_ylabel("observation -> action p50 (ms)")
        lat.set_yscale("log")
        lat.set_xlabel("uplink (Mbit/s)")
        for ax in (ok, lat):
            ax.set_xscale("log")
            ax.grid(alpha=0.3, which="both")
        ok.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def format_table(rows: list[dict[str, Any]]) -> str:
    head = (f"{'codec':<34}{'mode':<10}{'uplink':>10}{'delay':>7}{'loss':>6}{'success':>9}"
            f"{'p50 ms':>8}{'p95 ms':>8}{'stalls':>12}{'up kbit/s':>10}"
            f"{'frames sent/recv/drop':>23}")
    lines = [head, "-" * len(head)]
    for r in rows:
        bw = "-" if r["bandwidth_mbit"] is None else f"{r['bandwidth_mbit']:g} M"
        stalls = f"{r['stalls']}/{r['steps']}"
        frames = f"{r['frames_sent']}/{r['frames_received']}/{r['frames_dropped']}"
        lines.append(
            f"{r['codec'][:33]:<34}{r['run_mode']:<10}{bw:>10}{r['delay_ms']:>5g}ms"
            f"{r['loss_pct']:>5g}%{r['successes']:>5}/{r['episodes']:<3}"
            f"{_f(r['obs_to_action_p50_ms'], '.0f'):>8}{_f(r['obs_to_action_p95_ms'], '.0f'):>8}"
            f"{stalls:>12}{_f(r['up_kbit_s'], '.0f'):>10}{frames:>23}")
    return "\n".join(lines)


def write_summary(args, cells: list[Cell], wall: float, measured: int) -> list[dict]:
    rows = gather(args.out, [] if args.gather_only else cells)
    summary = {"argv": [pathlib.Path(sys.argv[0]).name, *sys.argv[1:]],
               "shaper": args.shaper, "queue_ms": args.queue_ms,
               "within_points": args.within_points, "cells_this_run": measured,
               "wall_s_this_run": round(wall, 1), "rows": rows,
               "thinnest": thinnest(rows, args.within_points)}
    (args.out / "link.json").write_text(json.dumps(summary, indent=2) + "\n")
    with (args.out / "link.csv").open("w", newline="") as f:
        table = csv.writer(f)
        table.writerow(ROW_FIELDS)  # the same columns whatever was measured
        table.writerows([r[name] for name in ROW_FIELDS] for r in rows)
    if rows:
        plot(rows, args.out / "link.png")
    return rows


# ------------------------------------------------------------------ running


def _resolve(args) -> None:
    """Fill the grid from --quick or the full defaults; refuse what cannot run."""
    preset = QUICK if args.quick else FULL
    for name, value in preset.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    args.codec = list(dict.fromkeys(args.codec))
    if args.episodes < 1:
        raise ConfigError(f"--episodes {args.episodes} must be at least 1")
    for name in ("bandwidth_mbit", "delay_ms", "loss_pct"):
        setattr(args, name, sorted(set(getattr(args, name))))
    if any(not (b > 0 and math.isfinite(b)) for b in args.bandwidth_mbit):
        raise ConfigError(f"--bandwidth-mbit {args.bandwidth_mbit}: rates must be positive")
    if any(not (d >= 0 and math.isfinite(d)) for d in args.delay_ms) or not args.jitter_ms >= 0:
        raise ConfigError("--delay-ms and --jitter-ms must be non-negative")
    if any(not 0 <= p < 100 for p in args.loss_pct):
        raise ConfigError(f"--loss-pct {args.loss_pct}: percentages in [0, 100)")
    if not args.queue_ms > 0 or not args.down_mbit >= 0:
        raise ConfigError("--queue-ms must be positive and --down-mbit non-negative")
    if not args.control_freq > 0:
        raise ConfigError(f"--control-freq {args.control_freq} must be positive")
    if args.bisect_steps < 1:
        raise ConfigError(f"--bisect-steps {args.bisect_steps} must be at least 1")
    for spec in args.codec:
        name, options, _ = daemon_codec(spec)
        demo.split_codec_options(name, options)
    if args.shaper == "tbf" and not args.gather_only:
        why = netns.available()
        if why is not None:
            raise ConfigError(f"--shaper tbf does not work here: {why}")


class _Runner:
    """Measures cells (or keeps those done before), with a progress bar."""

    def __init__(self, args, total: int) -> None:
        self.args, self.total, self.done, self.measured = args, total, 0, 0
        self.t0 = time.perf_counter()

    def __call__(self, cell: Cell) -> dict[str, Any]:
        path = cell_path(self.args.out, cell)
        key = cell_key(self.args, cell)
        self.done += 1
        self._bar(cell)
        if path.exists():
            old = json.loads(path.read_text())
            if old.get("key") == key:
                print("  done before, kept", flush=True)
                return row(old)
        record = {"key": key, **measure(self.args, cell)}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=1) + "\n")
        tmp.replace(path)
        self.measured += 1
        r = row(record)
        print(f"  {r['successes']}/{r['episodes']} success, obs->action p50 "
              f"{_f(r['obs_to_action_p50_ms'], '.0f')} ms, {r['stalls']} stalls, "
              f"up {_f(r['up_kbit_s'], '.0f')} kbit/s, frames dropped {r['frames_dropped']} "
              f"({record['result']['wall_s']:.0f} s)", flush=True)
        return r

    def _bar(self, cell: Cell) -> None:
        elapsed = time.perf_counter() - self.t0
        width = 24
        filled = width * (self.done - 1) // max(1, self.total)
        eta = ""
        if self.measured and self.done > 1:
            eta = f", ~{elapsed / (self.done - 1) * (self.total - self.done + 1) / 60:.0f} min left"
        print(f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} "
              f"{cell.label()} ({elapsed / 60:.1f} min{eta})", flush=True)


def bisect_rates(args, runner: _Runner, rows: list[dict[str, Any]]) -> None:
    """Per codec, delay and loss: measure geometric midpoints between the thinnest passing
    and the widest failing uplink rate (below the thinnest: a quarter of it)."""
    for _ in range(args.bisect_steps):
        added = False
        for t in thinnest(rows, args.within_points):
            if t["lockstep_success_rate"] is None or t["thinnest_mbit"] is None:
                continue  # no verdict, or even the widest rate fails
            hi = t["thinnest_mbit"]
            lo = t["widest_failing_mbit"] or hi / 4
            mid = float(f"{math.sqrt(lo * hi):.3g}")
            if not lo < mid < hi:
                continue
            rows.append(runner(Cell(t["codec"], "realtime", mid, t["delay_ms"], t["loss_pct"])))
            added = True
        if not added:
            return


def run_bench(args) -> int:
    _resolve(args)
    if not log.isEnabledFor(logging.DEBUG):  # a line per child and session, every cell
        for name in ("sparc_stream.procs", "sparc_stream.session"):
            logging.getLogger(name).setLevel(logging.WARNING)
    args.out.mkdir(parents=True, exist_ok=True)
    cells = [] if args.gather_only else grid(args)
    runner = _Runner(args, len(cells))
    shaping = ("kernel tc tbf on a veth pair (delay, loss: relay)" if args.shaper == "tbf"
               else "user-space relay (rate, queue, delay, loss)")
    if cells:
        print(f"sparc bench link: {len(cells)} cells, {args.task}, {args.episodes} episodes "
              f"each (seeds {args.seed}-{args.seed + args.episodes - 1}); link shaped by "
              f"{shaping}; {args.out}", flush=True)
    try:
        with sigterm_interrupts():
            rows = [runner(cell) for cell in cells]
            if args.bisect and not args.gather_only:
                runner.total += args.bisect_steps * len(args.codec) * len(
                    args.delay_ms) * len(args.loss_pct)
                bisect_rates(args, runner, rows)
    except (ChildFailed, TimeoutError) as e:
        print(f"sparc bench link failed: {e}", file=sys.stderr)
        return demo.EXIT_FAILED
    except KeyboardInterrupt:
        print("sparc bench link interrupted; every child stopped (finished cells are kept)",
              file=sys.stderr)
        return demo.EXIT_INTERRUPTED
    wall = time.perf_counter() - runner.t0
    rows = write_summary(args, cells + _bisected(args, rows, cells), wall, runner.measured)
    print()
    print(format_table(rows))
    for t in thinnest(rows, args.within_points):
        if t["lockstep_success_rate"] is not None:
            verdict = (f"{t['thinnest_mbit']:g} Mbit/s" if t["thinnest_mbit"] is not None
                       else "none of the rates measured")
            print(f"thinnest uplink within {args.within_points:g} points of lockstep "
                  f"({100 * t['lockstep_success_rate']:.0f} %): {t['codec']} at "
                  f"{t['delay_ms']:g} ms, {t['loss_pct']:g} % loss: {verdict}")
    print(f"{runner.measured} cells measured in {wall / 60:.1f} min; "
          f"{args.out}/link.json, .csv, .png")
    return 0


def _bisected(args, rows: list[dict], cells: list[Cell]) -> list[Cell]:
    """The cells --bisect added, for the summary."""
    known = set(cells)
    extra = [Cell(r["codec"], r["run_mode"], r["bandwidth_mbit"], r["delay_ms"], r["loss_pct"])
             for r in rows]
    return [c for c in extra if c not in known]


def run(args) -> int:
    try:
        return run_bench(args)
    except ConfigError as e:
        log.error("bench link: %s", e)
        return 2
