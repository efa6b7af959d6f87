"""`sparc demo --rerun PATH.rrd`: one rerun recording of the run, written after it ended.

The sim records its camera frames, executed actions, stalls and latency while
it runs (``sim_client.recording``, entities ``sim/...``); the server records the
frames it decoded, where their bits went and its latency (``server.recording``,
entities ``server/...`` and ``latency/server/...``). After the run the
demo replays every frame it heard through decoders opened as the server opens its
(``codec.streams``, same codec, options and weights; decoding is
deterministic, so these are the images the policy saw) and adds, per camera
and observation (timeline ``obs_seq``, shared with the sim's part):

    codec/<cam>/decoded   the decoded frame
    codec/<cam>/error     |decoded - raw|, mean over RGB, as a heat map
    codec/<cam>/bits      learned codecs: bits the entropy coder spent per latent position
                          (``codec.allocation``: summed over channels; z is not included),
                          upsampled to the frame
    codec/<cam>/mask      learned codecs: fraction of latent channels kept per position
    codec/<cam>/bpp       latent_bytes * 8 / (H * W)
    latency/<stage>_ms    the demo's per-observation stages
    server/chunk          every action chunk (and server/first_action)

The parts are joined into one recording with ``rerun rrd route`` (the rerun
CLI ships with rerun-sdk). Importing this module is light; ``write`` loads
torch through the decoders, which is why the demo only calls it at the end.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import shutil
import subprocess
import sys
from typing import Any

import numpy as np

from sparc_stream.demo_report import stage_samples
from sparc_stream.recording import APPLICATION_ID, heat

log = logging.getLogger(__name__)

RECORDING_ID = "sparc-demo"
BITS_LEARNED = "coded bits per latent position (y, summed over channels)"
BITS_NONE = "no per-position bits for this codec: decoded-minus-raw error maps only"


def _log_frames(rec, rr, observer, decoders: dict) -> tuple[int, int]:
    from codec.allocation import bits_and_mask
    from codec.api import CodecError

    decoded = failed = 0
    frames = {(f.camera, f.seq): f for f in observer.frames}
    for cam, seq in sorted(frames, key=lambda k: (k[0], k[1])):
        frame = frames[(cam, seq)]
        obs = observer.obs.get(frame.obs_seq)
        if obs is None or cam not in decoders:
            continue
        try:
            image = decoders[cam].decode(frame, np.array(obs.state))
        except CodecError as e:  # a frame the demo missed: the stream resumes at a refresh
            failed += 1
            log.info("recording: %s frame %d not decoded: %s", cam, seq, e)
            continue
        decoded += 1
        rec.set_time("obs_seq", sequence=frame.obs_seq)
        rec.log(f"codec/{cam}/decoded", rr.Image(image))
        rec.log(f"codec/{cam}/bpp", rr.Scalars([8.0 * frame.latent_bytes / image[..., 0].size]))
        raw = observer.raw.get((frame.obs_seq, cam))
        if raw is not None:
            err = np.abs(image.astype(np.int16) - raw.astype(np.int16)).mean(axis=-1)
            rec.log(f"codec/{cam}/error", rr.Image(heat(err, vmax=64.0)))
        maps = bits_and_mask(decoders[cam], image.shape[:2])
        if maps is not None:
            rec.log(f"codec/{cam}/bits", rr.Image(heat(maps[0])))
            rec.log(f"codec/{cam}/mask", rr.Image(heat(maps[1], vmax=1.0)))
    return decoded, failed


def _log_latency(rec, rr, records: list[dict], cameras: tuple[str, ...]) -> None:
    for r in records:
        one = stage_samples([r], cameras)
        rec.set_time("obs_seq", sequence=r["seq"])
        for stage, values in one.items():
            if values:
                rec.log(f"latency/{stage.replace('-', '_')}_ms", rr.Scalars(values))


def _log_actions(rec, rr, actions) -> None:
    for msg in actions:
        rec.set_time("obs_seq", sequence=msg.obs_seq)
        rec.log("server/chunk", rr.Tensor(np.asarray(msg.actions), dim_names=("step", "dim")))
        rec.log("server/first_action", rr.Scalars(np.asarray(msg.actions[0], np.float64)))


def _rerun_cli() -> str | None:
    beside = pathlib.Path(sys.executable).with_name("rerun")
    return str(beside) if beside.exists() else shutil.which("rerun")


def _join(parts: list[pathlib.Path], out: pathlib.Path) -> bool:
    """One recording from the parts (same recording id); False if the rerun CLI is missing."""
    cli = _rerun_cli()
    if cli is None:
        return False
    # Into a file of its own, renamed at the end: routing into one of its own inputs (--rerun
    # inside --workdir) reads what it writes and grows without end.
    tmp = out.with_name(out.name + ".joining")
    subprocess.run([cli, "rrd", "route", "--recording-id", RECORDING_ID, "--application-id",
                    APPLICATION_ID, *map(str, parts), "-o", str(tmp)], check=True,
                   capture_output=True, timeout=300)
    os.replace(tmp, out)
    return True


def write(path: pathlib.Path, observer, report: dict[str, Any], workdir: pathlib.Path,
          codec: str, options: dict[str, Any], weights: str) -> dict[str, Any]:
    import rerun as rr

    from codec.allocation import is_learned
    from codec.streams import open_decoders

    cameras = tuple(observer.cameras)
    decoders = open_decoders(codec, cameras, options, weights)
    part = workdir / "demo-replay.rrd"  # not demo.rrd: --rerun may name that file in workdir
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=RECORDING_ID)
    rec.save(str(part))
    decoded, failed = _log_frames(rec, rr, observer, decoders)
    sim = json.loads((workdir / "sim.json").read_text())
    _log_latency(rec, rr, sim.get("observations", []), cameras)
    _log_actions(rec, rr, observer.actions)
    rec.flush()
    rec.disconnect()
    learned = any(is_learned(d) for d in decoders.values())
    parts = [p for p in (workdir / "sim.rrd", workdir / "server.rrd", part) if p.exists()]
    path.parent.mkdir(parents=True, exist_ok=True)
    joined = _join(parts, path)
    if not joined and part.resolve() != path.resolve():
        shutil.copyfile(part, path)
        log.warning("no rerun CLI: the sim's and the server's parts stay in %s", workdir)
    return {"path": str(path), "parts": [str(p) for p in parts], "joined": joined,
            "frames_decoded": decoded, "frames_not_decoded": failed,
            "bits": BITS_LEARNED if learned else BITS_NONE}
