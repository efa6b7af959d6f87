"""`sparc demo`: the sim, the edge and the server as three processes on loopback, one table.

    sparc demo                                   # 20 Lift episodes, shipped policy and codec
    sparc demo --run-mode realtime               # 20 Hz wall clock, async action chunking
    sparc demo --codec jpeg --codec-option quality=50 --episodes 10 --json runs/demo.json
    sparc demo --rerun runs/demo.rrd             # frames, decoded frames, bits, masks, latency

Each daemon is a child process (``python -m sparc_stream.cli server|edge|sim``)
and a Zenoh peer on its own 127.0.0.1 port, connected to the others explicitly
(no router, multicast and gossip scouting off). The demo itself is a fourth
peer that listens for telemetry (and, with ``--rerun``, for every frame).
When the sim has run its episodes the demo stops the edge and the server,
reads the sim's results and prints success, bpp, bytes on the wire and the
per-stage latency (see :mod:`sparc_stream.demo_report`). A child that dies
fails the demo with its log tail; Ctrl-C stops every child (SIGTERM, then
SIGKILL after a timeout). This module imports no torch and no MuJoCo: the
children do the work.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pathlib
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

import yaml

from sparc_stream import demo_capture, demo_report
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import AGGREGATIONS, SimConfig
from sparc_stream.procs import Child, ChildFailed, Group, sigterm_interrupts
from sparc_stream.session import TRANSPORT, ZenohConfig, loopback, open_session

log = logging.getLogger(__name__)

ROBOT = "robot0"
DEFAULT_EPISODES = 20  # under a minute lockstep on 2 CPU cores, and a useful Wilson interval
DEFAULT_SEED = 42  # `sparc eval`'s default: episode i uses seed 42 + i
EXIT_FAILED, EXIT_INTERRUPTED = 1, 130
ROLES = ("server", "edge", "sim")  # start order; they stop in reverse


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_episode_arguments(p, DEFAULT_EPISODES, f"{DEFAULT_EPISODES}: under a minute lockstep, "
                          "about two minutes realtime on 2 CPU cores")
    # Lockstep by default: it reproduces `sparc eval`. In real time on a CPU-only machine the
    # answer comes ~3 control steps late at 20 Hz and the shipped policy, trained without
    # latency, still loses a Lift episode or two to it (18/20 realtime vs 20/20 lockstep on
    # seeds 42-61, results/demo_realtime_aligned.json; the 13-17/20 of the other
    # results/demo_realtime*.json were measured before the queue placed a chunk by the
    # actions executed since its observation).
    p.add_argument("--run-mode", choices=("realtime", "lockstep"), default="lockstep",
                   help="lockstep: the sim waits for every chunk (reproduces `sparc eval`); "
                        "realtime: 20 Hz wall clock with the async action queue")
    add_realtime_arguments(p)
    p.add_argument("--extra-latency-ms", type=float, default=0.0,
                   help="realtime: hold every action chunk back this much longer at the robot "
                        "(emulates a slow uplink)")
    p.add_argument("--extra-jitter-ms", type=float, default=0.0,
                   help="realtime: plus a uniform random delay up to this")
    # SPARC by default: the zoo's `sparc` is the lowest-bpp SPARC point whose lockstep
    # success stays within 5 points of raw frames on every task (codec/zoo/sparc.json).
    p.add_argument("--codec", default="sparc",
                   help="codec of every camera stream (any codec.registry name: sparc, "
                        "hyperprior, jpeg, webp, h264, raw, ...)")
    p.add_argument("--codec-option", action="append", default=[], metavar="KEY=VALUE",
                   help="codec option, repeatable (quality=50, crf=38, mask_ratio=0.5); each "
                        "side gets the options its constructor takes")
    p.add_argument("--codec-weights", default="",
                   help="weights of a learned codec (empty: the shipped codec/zoo model)")
    add_daemon_arguments(p)
    p.add_argument("--json", type=pathlib.Path, default=None, help="write the figures here")
    p.add_argument("--rerun", type=pathlib.Path, default=None, metavar="PATH.rrd",
                   help="record camera and decoded frames, bit allocation, masks, bpp, "
                        "latency and actions to this rerun file")
    p.add_argument("--workdir", type=pathlib.Path, default=None,
                   help="logs and results of the children (default: runs/demo/<time>)")
    add_supervision_arguments(p)


def add_episode_arguments(p: argparse.ArgumentParser, episodes: int | None,
                          default_help: str) -> None:
    """--task, --episodes, --seed (shared with `sparc bench link`)."""
    p.add_argument("--task", default="lift", help="task to run (lift, stack, pickplacecan)")
    p.add_argument("--episodes", type=int, default=episodes,
                   help=f"episodes to run (default {default_help})")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help="episode i uses seed SEED + i, as `sparc eval` does")


def add_realtime_arguments(p: argparse.ArgumentParser) -> None:
    """How the realtime robot runs (shared with `sparc bench link`)."""
    p.add_argument("--control-freq", type=float, default=20.0,
                   help="realtime: control steps per wall-clock second; below the env's 20 Hz "
                        "the sim runs in slow motion, for machines too slow to serve 20 Hz")
    p.add_argument("--chunk-size-threshold", type=float,
                   default=SimConfig().chunk_size_threshold,
                   help="realtime: ask for the next chunk when the queue falls to this "
                        "fraction of a chunk (or to the measured round trip plus a margin, "
                        "if that is more); 1 asks as soon as the last answer came")
    p.add_argument("--aggregation", default=None, choices=AGGREGATIONS,
                   help="realtime: how overlapping chunks merge (default: the sim's, "
                        f"{SimConfig().aggregation})")
    p.add_argument("--committed", choices=("auto", "off"), default="auto",
                   help="realtime: send the policy the actions the robot is committed to "
                        "(auto: when the server's policy conditions on them)")
    p.add_argument("--guidance", choices=("none", "rtc"), default="none",
                   help="realtime: rtc steers a policy trained without delays towards the "
                        "committed actions the robot sends (inference-time RTC)")
    p.add_argument("--flow-steps", type=int, default=None,
                   help="Euler steps of the server's flow policy per answer (default: its "
                        "manifest's); fewer answer sooner")
    p.add_argument("--reanchor", action=argparse.BooleanOptionalAction,
                   default=SimConfig().reanchor,
                   help="realtime: shift each arriving chunk by the pose its rows for the "
                        "actions executed since its observation would have moved and those "
                        "actions did not (the policy's first correction is still made)")
    p.add_argument("--look-before-grip", action=argparse.BooleanOptionalAction,
                   default=SimConfig().look_before_grip,
                   help="realtime: stop before a gripper change planned from an older pose "
                        "and make it from the answer to an observation of the still pose")
    p.add_argument("--hold-for-answer", action="store_true",
                   help="realtime: execute the rows lockstep executes, then hold the pose "
                        "until the next answer (a late answer costs time, not precision)")
    p.add_argument("--max-in-flight", type=int, default=SimConfig().max_in_flight,
                   help="realtime: observations awaiting their answer at once (0: as many "
                        "as the measured round trip needs, one up to half a chunk)")


def add_daemon_arguments(p: argparse.ArgumentParser) -> None:
    """Policy, frame size and threads of the daemons (shared with `sparc bench link`)."""
    p.add_argument("--policy-path", default="",
                   help="policy checkpoint (empty: the shipped server/zoo/default_policy)")
    p.add_argument("--image-size", type=int, default=128, help="camera frame side in pixels")
    p.add_argument("--threads", type=int, default=1, help="torch threads of edge and server")
    p.add_argument("--batch-cameras", action="store_true",
                   help="edge and server run a learned codec's transforms once per "
                        "observation over all cameras (on a CPU host it only delays the "
                        "first camera: results/batching)")


def add_supervision_arguments(p: argparse.ArgumentParser) -> None:
    """Start-up, run and stop timeouts of the children (shared with `sparc bench link`)."""
    p.add_argument("--startup-timeout", type=float, default=300.0,
                   help="seconds the sim waits for the edge and the server to come up")
    p.add_argument("--timeout", type=float, default=None,
                   help="give up when the sim has not finished after this many seconds")
    p.add_argument("--stop-timeout", type=float, default=15.0,
                   help="seconds a child gets to stop after SIGTERM before SIGKILL")


def _options(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--codec-option expects KEY=VALUE, got {item!r}")
        out[key.replace("-", "_")] = value
    return out


def split_codec_options(codec: str, options: dict[str, str]) -> tuple[dict, dict]:
    """(edge options, server options): each side's constructor takes only its own."""
    if not options:
        return {}, {}
    from codec.api import CodecError
    from codec.streams import split_options  # only with options: a learned codec imports torch

    try:
        return split_options(codec, options)
    except CodecError as e:  # an unknown codec too: one error line, as for a bad option
        raise ConfigError(str(e)) from e


def _batch(args) -> list[str]:
    return ["--batch-cameras"] if args.batch_cameras else []


def _served_record(args) -> dict[str, Any]:
    """The sidecar of the policy the server loads ({} for one without a readable sidecar)."""
    from server import DEFAULT_POLICY
    from server.policy.base import CheckpointError
    from server.policy.checkpoint import read_sidecar, resolve

    try:
        return read_sidecar(resolve(pathlib.Path(args.policy_path or DEFAULT_POLICY)))
    except CheckpointError as e:
        log.warning("demo: the served policy's sidecar: %s", e)
        return {}


def served_flow_steps(args, record: dict[str, Any] | None = None) -> int | None:
    """The Euler steps the server's flow policy samples with: ``--flow-steps``, else its
    manifest's (None for a policy without one). ``record``: its sidecar, if already read."""
    if args.flow_steps is not None:
        return args.flow_steps
    return (_served_record(args) if record is None else record).get("config", {}).get(
        "flow_steps")


def served_policy_weights(args, record: dict[str, Any] | None = None) -> str | None:
    """The weights hash of the policy the server serves: its sidecar's, which the server
    checks the weights against when it loads them. One path (the zoo's) holds another
    policy after a retrain; the hash tells them apart. ``record``: the sidecar, if read."""
    return (_served_record(args) if record is None else record).get("weights_hash")


def _policy_options(args) -> list[str]:
    options = [*([f"guidance={args.guidance}"] if args.guidance != "none" else []),
               *([f"flow_steps={args.flow_steps}"] if args.flow_steps is not None else [])]
    return ["--policy-options", *options] if options else []


def _kv(options: dict[str, str]) -> list[str]:
    return ["--codec-options", *(f"{k}={v}" for k, v in options.items())] if options else []


def _zenoh(listen: str, connect: list[str], config: pathlib.Path) -> list[str]:
    return ["--mode", "peer", "--listen", listen, "--connect", *connect, "--zenoh-config",
            str(config), "--no-multicast-scouting", "--no-gossip-scouting"]


BASE_ARGV = [sys.executable, "-m", "sparc_stream.cli", "--log-level=INFO"]


def demo_links(eps: dict[str, str]) -> dict[str, list[str]]:
    """Who connects to whom in the demo: every peer to those started before it."""
    return {"server": [eps["observer"]], "edge": [eps["observer"], eps["server"]],
            "sim": [eps["observer"], eps["server"], eps["edge"]]}


def child_argvs(args, eps: dict[str, str], workdir: pathlib.Path, zconf: pathlib.Path,
                edge_opts: dict, server_opts: dict,
                links: dict[str, list[str]] | None = None) -> dict[str, list[str]]:
    """The command line of each daemon: it listens on ``eps[role]`` and connects to
    ``links[role]`` (default :func:`demo_links`)."""
    links = links or demo_links(eps)
    # One token: the CLI finds the subcommand among the words that do not start with "-".
    base = BASE_ARGV
    common = ["--robot", ROBOT, "--telemetry-period-s", "1.0"]
    codec = ["--codec", args.codec, *(["--codec-weights", args.codec_weights]
                                      if args.codec_weights else [])]
    size = ["--image-height", str(args.image_size), "--image-width", str(args.image_size)]
    seeds = [str(args.seed + i) for i in range(args.episodes)]
    return {
        "server": [*base, "server", *common, *codec, *_kv(server_opts),
                   *(["--policy-path", args.policy_path] if args.policy_path else []),
                   *_policy_options(args),
                   "--threads", str(args.threads), *_batch(args),
                   *(["--rerun", str(workdir / "server.rrd")] if args.rerun else []),
                   *_zenoh(eps["server"], links["server"], zconf)],
        "edge": [*base, "edge", *common, *codec, *_kv(edge_opts), *size,
                 "--threads", str(args.threads), *_batch(args),
                 *_zenoh(eps["edge"], links["edge"], zconf)],
        "sim": [*base, "sim", *common, "--task", args.task, *size, "--seeds", *seeds,
                "--run-mode", args.run_mode, "--control-freq", str(args.control_freq),
                "--chunk-size-threshold", str(args.chunk_size_threshold),
                *(["--aggregation", args.aggregation] if args.aggregation else []),
                "--extra-latency-ms", str(args.extra_latency_ms),
                "--extra-jitter-ms", str(args.extra_jitter_ms), "--committed", args.committed,
                "--max-in-flight", str(args.max_in_flight),
                *(["--hold-for-answer"] if args.hold_for_answer else []),
                *([] if args.reanchor else ["--no-reanchor"]),
                "--look-before-grip" if args.look_before_grip else "--no-look-before-grip",
                "--results-json", str(workdir / "sim.json"),
                "--startup-timeout-s", str(args.startup_timeout),
                *(["--rerun", str(workdir / "sim.rrd")] if args.rerun else []),
                *_zenoh(eps["sim"], links["sim"], zconf)],
    }


def write_zenoh_config(workdir: pathlib.Path) -> pathlib.Path:
    path = workdir / "zenoh.json5"
    path.write_text(json.dumps({"transport": TRANSPORT}, indent=2) + "\n")
    return path


class _Progress:
    """Echo the sim's episode lines while the demo waits."""

    def __init__(self, path: pathlib.Path) -> None:
        self._path, self._offset = path, 0

    def __call__(self) -> None:
        try:
            with open(self._path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return
        end = data.rfind(b"\n") + 1
        self._offset += end
        for line in data[:end].decode(errors="replace").splitlines():
            if "sim_client.daemon: episode" in line or "peers up" in line:
                print("  " + line.split(": ", 1)[-1], flush=True)


def _wait_for_sim(group: Group, sim_log: pathlib.Path, timeout: float | None) -> int:
    progress = _Progress(sim_log)
    deadline = None if timeout is None else time.monotonic() + timeout
    sim = next(c for c in group.children if c.name == "sim")
    while True:
        progress()
        group.check(allowed=("sim",))
        code = sim.poll()
        if code is not None:
            progress()
            return code
        if deadline is not None and time.monotonic() > deadline:
            raise TimeoutError(f"the sim has not finished after {timeout:.0f} s")
        time.sleep(0.25)


def supervise(args, group: Group, observer_cfg: ZenohConfig, workdir: pathlib.Path,
              settle_s: float = 0.0, watch: Callable[[Group, Any], None] | None = None):
    """Run the children until the sim is done (then ``settle_s`` more, for the others' last
    telemetry); stop them all, whatever happens. The observer.

    ``watch(group, observer)``, if given, runs instead of the wait for the sim, from the
    children's start to when it returns (`sparc bench soak` samples them, then ends the
    sim itself)."""
    with open_session(observer_cfg) as zs:
        observer = demo_capture.Observer(zs, ROBOT, capture=args.rerun is not None)
        try:
            group.start()
            if watch is not None:
                watch(group, observer)
            elif _wait_for_sim(group, workdir / "sim.log", args.timeout) != 0:
                raise next(c for c in group.children if c.name == "sim").failure()
            if settle_s > 0:
                time.sleep(settle_s)
                group.check(allowed=("sim",))
        finally:
            # A second Ctrl-C must not cut the shutdown short and leave children behind;
            # SIGKILL after --stop-timeout bounds it.
            sigint = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                group.stop(args.stop_timeout)
            finally:
                signal.signal(signal.SIGINT, sigint)
            observer.close()
    return observer


def run_demo(args) -> int:
    if args.episodes < 1:
        raise ConfigError(f"--episodes {args.episodes} must be at least 1")
    if not args.control_freq > 0:
        raise ConfigError(f"--control-freq {args.control_freq} must be positive")
    if args.rerun is not None and args.rerun.suffix != ".rrd":
        raise ConfigError(f"--rerun {args.rerun} must name a .rrd file")
    edge_opts, server_opts = split_codec_options(args.codec, _options(args.codec_option))
    workdir = args.workdir or pathlib.Path("runs/demo") / time.strftime("%Y%m%d-%H%M%S")
    workdir.mkdir(parents=True, exist_ok=True)
    zconf = write_zenoh_config(workdir)
    eps = {name: loopback() for name in (*ROLES, "observer")}
    argvs = child_argvs(args, eps, workdir, zconf, edge_opts, server_opts)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    group = Group(Child(name, argvs[name], workdir / f"{name}.log", env) for name in ROLES)
    observer_cfg = ZenohConfig(mode="peer", listen=(eps["observer"],), zenoh_config=zconf,
                               gossip_scouting=False, scouting_delay_ms=0)
    print(f"sparc demo: {args.episodes} {args.task} episodes, codec {args.codec}, "
          f"{args.run_mode}; logs in {workdir}", flush=True)
    t0 = time.perf_counter()
    try:
        with sigterm_interrupts():
            observer = supervise(args, group, observer_cfg, workdir)
    except (ChildFailed, TimeoutError) as e:
        print(f"sparc demo failed: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("sparc demo interrupted; every child stopped", file=sys.stderr)
        return EXIT_INTERRUPTED
    _finish(args, workdir, observer, time.perf_counter() - t0, server_opts)
    return 0


def _finish(args, workdir: pathlib.Path, observer, wall: float, server_opts: dict) -> None:
    """The table; the recording and the JSON file when asked for."""
    report = _report(args, workdir, observer, wall)
    print(demo_report.format_table(report["summary"], report["title"]), flush=True)
    if args.rerun is not None:
        from sparc_stream import demo_rerun

        # The children read KEY=VALUE as YAML scalars; the recording's decoders must too.
        options = {k: yaml.safe_load(v) for k, v in server_opts.items()}
        report["rerun"] = demo_rerun.write(args.rerun, observer, report, workdir, args.codec,
                                           options, args.codec_weights)
        print(f"rerun recording: {report['rerun']['path']} ({report['rerun']['bits']})")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")


def _report(args, workdir: pathlib.Path, observer, wall: float) -> dict[str, Any]:
    sim = json.loads((workdir / "sim.json").read_text())
    cameras = tuple(observer.cameras or sim.get("cameras", ()))
    summary = demo_report.summarize(sim, cameras, args.image_size, args.image_size)
    info = observer.codec_info()
    served = _served_record(args)  # read once: the policy's hash and its flow steps
    seeds = summary["seeds"]
    mode = (f"realtime {args.control_freq:g} Hz" if args.run_mode == "realtime"
            else args.run_mode)
    title = (f"sparc demo: {args.task}, {summary['episodes']} episodes (seeds "
             f"{seeds[0]}-{seeds[-1]}), {mode}, codec {info.get('codec', args.codec)} "
             f"model {info.get('model') or '-'} weights {info.get('weights_hash', '')[:12] or '-'}"
             f", {len(cameras)} cameras {args.image_size}x{args.image_size}, {wall:.0f} s")
    return {"title": title, "summary": summary, "codec": {**info, "name": args.codec,
            "options": args.codec_option}, "wall_s": round(wall, 1), "workdir": str(workdir),
            "policy": args.policy_path or "server/zoo/default_policy.safetensors",
            "policy_weights": served_policy_weights(args, served),
            "guidance": args.guidance, "flow_steps": served_flow_steps(args, served),
            "telemetry": observer.telemetry(), "argv": sys.argv,
            "sim": {k: v for k, v in sim.items() if k != "observations"}}


def run(args) -> int:
    try:
        return run_demo(args)
    except ConfigError as e:
        log.error("demo: %s", e)
        return 2

