"""The one `sparc` console script: argparse subcommands, each living in its own module.

A subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their subcommand runs, so ``sparc --help`` and
the light commands never import torch or MuJoCo.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from sparc_stream.config import ConfigError

# name -> (module, one-line help). Nested names ("train policy") become sub-subcommands.
COMMANDS: dict[str, tuple[str, str]] = {
    "compress": ("codec.cli_compress", "compress one image to a file with any codec"),
    "decompress": ("codec.cli_decompress", "decompress a file written by `sparc compress`"),
    "bench codec": ("codec.bench", "per-component codec latency, memory and bytes (paper Table 2)"),
    "bench sweep": ("sim_client.sweep", "closed-loop success vs bpp over codec settings "
                    "(resumable cells, parallel episodes)"),
    "bench link": ("sparc_stream.link_bench", "the real daemons over an emulated constrained "
                   "uplink: success, latency, stalls, bytes and drops per codec and link"),
    "bench soak": ("sparc_stream.soak", "the daemons streaming for minutes through a faulty "
                   "relay: RSS slope, throughput, refreshes, drops, latency, exits"),
    "train codec": ("server.codec_train_cli", "train the learned codec"),
    "train policy": ("server.train_cli", "train the default flow-matching policy"),
    "record": ("sim_client.record", "record scripted-expert demonstrations to robomimic HDF5"),
    "corrections": ("sim_client.corrections", "expert chunks for the states a delayed robot "
                    "reaches, from the demos (training data for real-time chunking)"),
    "dagger": ("sim_client.dagger", "the policy drives under a replayed delay, the expert "
               "labels each observation (training data for real-time chunking)"),
    "frame": ("sim_client.frame", "render one camera frame of a task to an image file"),
    "experts": ("sim_client.expert_eval", "measure scripted-expert success rates"),
    "eval": ("sim_client.evaluate", "closed-loop policy success per task (lockstep)"),
    "eval-table": ("sim_client.eval_table", "one markdown table of `sparc eval --json` reports "
                   "(task x delay x method)"),
    "eval-codec": ("server.codec_eval", "classical and learned codecs offline on held-out "
                   "frames: bytes, PSNR, action distortion per task; masks, bit maps"),
    "report": ("sim_client.report", "docs/RESULTS.md and its plots from the committed "
               "results/*.json alone"),
    "export policy": ("server.policy.export", "ship a trained policy and its eval to the zoo"),
    "edge": ("edge.daemon", "edge daemon: encode camera frames and publish them on Zenoh"),
    "server": ("server.daemon", "server daemon: decode frames, run the policy, publish actions"),
    "sim": ("sim_client.daemon", "robosuite sim client with an async action queue"),
    "demo": ("sparc_stream.demo", "local demo: sim + edge + server on loopback"),
    "relay": ("sparc_stream.relay", "fault-injecting relay between the edge's and the server's "
              "Zenoh sessions (drop, duplicate, reorder, delay, corrupt)"),
    "router": ("sparc_stream.router", "a Zenoh router (where no zenohd binary is installed)"),
    "deploy certs": ("sparc_stream.deploy", "a deployment's CA and certificates, and the router's "
                     "access control, for the daemons' --tls-dir"),
}


def _build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, dict]:
    parser = argparse.ArgumentParser(prog="sparc", description=__doc__.splitlines()[0])
    parser.add_argument("--log-level", default="INFO", help="logging level (DEBUG, INFO, ...)")
    subs = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    targets: dict[str, str] = {}
    for name, (module, help_) in COMMANDS.items():
        parts = name.split()
        if len(parts) == 1:
            p = subs.add_parser(parts[0], help=help_, description=help_)
        else:
            if parts[0] not in groups:
                g = subs.add_parser(parts[0], help=f"{parts[0]} commands")
                groups[parts[0]] = g.add_subparsers(dest="subcommand", metavar="WHAT",
                                                    required=True)
            p = groups[parts[0]].add_parser(parts[1], help=help_, description=help_)
        p.set_defaults(_module=module)
        targets[name] = module
        # Import the module's arguments only for the subcommand actually asked for,
        # so `sparc edge --help` documents every option without importing torch elsewhere.
        if _wants(argv, parts):
            importlib.import_module(module).add_arguments(p)
    return parser, targets


def _wants(argv: list[str], parts: list[str]) -> bool:
    words, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--log-level":  # the one top-level option that takes a value
            skip = True
        elif not a.startswith("-"):
            words.append(a)
    return words[: len(parts)] == parts


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, _ = _build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except ConfigError as e:  # a bad option or config file: say which, no traceback
        print(f"sparc {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
