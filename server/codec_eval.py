"""`sparc eval-codec`: codecs offline, on held-out demo frames, through the policy.

The rate-distortion of the classical codecs and the learned ladders, per task:

    sparc eval-codec --codec jpeg:quality=5 --codec jpeg:quality=20 --codec webp:quality=5 \\
        --codec h264:crf=40 --codec h264:crf=46 --codec h265:crf=40 \\
        --model perceptual-temporal-q1 --model sparc \\
        --frames data/heldout_*.hdf5 --json results/rd/rd.json --plot results/rd/rd.png

and the learned codecs' masks and where their bits go:

    sparc eval-codec --model perceptual-q1 --model codec/zoo/sparc-pq1-q1.safetensors \\
        --frames data/heldout_*.hdf5 --json results/eval_codec.json --plot results/eval_codec.png \\
        --maps results/bitmaps

``--codec`` takes a setting as `sparc bench sweep --codec` does (``NAME[:K=V,...]``,
:func:`codec.streams.parse_spec`): ``jpeg`` / ``webp`` ``quality`` 1-100; ``h264`` /
``h265`` ``crf`` 0-51 (or ``bitrate`` in bit/s), ``gop`` (sent frames between key
frames, default 30), ``preset`` (default veryfast), always zerolatency without
B-frames; ``png``, ``jp2`` (``rate_x1000``), ``raw``; a learned codec as
``sparc:weights=NAME_OR_PATH``. ``--model NAME`` is the learned codec with those
weights (a zoo name or a .safetensors).

Each demo is streamed as the robot sends it: one observation every ``--spacing``
control steps, all cameras, through the real stream encoder and decoder, opened as
the closed-loop eval opens them (:class:`sim_client.evaluate.CodecStreams`: real
bytes, a stateful codec's state carried frame to frame, a refresh at each demo's
start). Per setting, overall and per task (``demo.task``): bytes of the frame's
coded image as bpp (y + z for a learned codec, the bitstream for a classical one,
as the closed-loop eval counts them) and PSNR. Through the frozen policy: its
action loss on the decoded frames against the same loss on the raw frames (same
flow noise), and the mean squared difference between the chunk it infers from the
decoded frames and from the raw ones (same seed). Learned codecs also: the share
of latent entries masked per camera, a check that the decoder's image is the
encoder side's own reconstruction bit for bit (``decode_mismatches``), and with
``--maps``, for the first frames of each camera, raw | decoded | bits per latent
position (summed over channels) | share of channels kept — where the codec spends
its bits. ``--plot``: one row per task, bpp (log) against PSNR and against action
distortion, one line per ladder (:func:`codec.streams.family`).
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import sys
from typing import Any

import numpy as np

from server import DEFAULT_POLICY
from sparc_stream.config import ConfigError, expand_patterns

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", action="append", default=[], metavar="NAME",
                        help="zoo name or .safetensors of a learned codec (repeatable)")
    parser.add_argument("--codec", action="append", default=[], metavar="NAME[:K=V,...]",
                        help="a codec setting, as `sparc bench sweep --codec` takes it "
                             "(repeatable): jpeg:quality=10, h264:crf=46, "
                             "sparc:weights=sparc-pq1-q1 ...")
    parser.add_argument("--frames", nargs="+", required=True,
                        help="held-out demo files (seeds no training run saw)")
    parser.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy checkpoint")
    parser.add_argument("--spacing", type=int, default=8,
                        help="control steps between the observations the stream sends")
    parser.add_argument("--max-demos", type=int, default=0, help="demos per file (0: all)")
    parser.add_argument("--maps", type=pathlib.Path, default=None,
                        help="write bit-allocation PNGs of the learned codecs here")
    parser.add_argument("--maps-per-camera", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=pathlib.Path, default=None)
    parser.add_argument("--plot", type=pathlib.Path, default=None)


def settings(args: argparse.Namespace) -> list[tuple[str | None, str, dict[str, Any]]]:
    """(label, codec name, options) of each setting asked for: the ``--codec`` specs
    (labelled as given), then the ``--model`` names (labelled by their model id)."""
    from codec.streams import CodecOptionError, parse_spec

    out: list[tuple[str | None, str, dict[str, Any]]] = []
    for spec in args.codec:
        try:
            name, options = parse_spec(spec)
        except CodecOptionError as e:
            raise ConfigError(f"--codec {spec!r}: {e}") from e
        if name is None:
            raise ConfigError(f"--codec {spec!r}: the raw frames are what every codec is "
                              f"measured against, not a codec to evaluate")
        out.append((spec, name, options))
    # The learned stream classes take any zoo model; the codec id follows the model
    # (hyperprior for one without a selector).
    out += [(None, "sparc", {"weights": str(m)}) for m in args.model]
    if not out:
        raise ConfigError("give at least one --codec SPEC or --model NAME")
    return out


def _demos(files: list[str], max_demos: int):
    from sparc_stream.dataset import iter_demos
    from sparc_stream.types import CAMERAS

    for f in files:
        for i, demo in enumerate(iter_demos(f, cameras=CAMERAS)):
            if max_demos and i >= max_demos:
                break
            yield demo


def _psnr(raw: np.ndarray, decoded: np.ndarray) -> float:
    mse = float(np.mean((decoded.astype(np.float64) - raw) ** 2))
    return float(10 * np.log10(255.0**2 / max(mse, 1e-10)))


def _psnr_policy(raw: np.ndarray, decoded: np.ndarray, size: int) -> float:
    """PSNR of both frames as the policy sees them: through its own resize to ``size``."""
    import torch

    from server.policy.modules import resize

    small = resize(torch.from_numpy(np.stack([raw, decoded])).permute(0, 3, 1, 2).double(),
                   size)
    return _psnr(small[0].numpy(), small[1].numpy())


def _policy_figures(policy, raw: list[np.ndarray], decoded: list[np.ndarray], demo, t: int,
                    seed: int) -> tuple[float, float, float]:
    """Action loss on raw and on decoded frames (same noise), and the squared difference
    of the chunks inferred from each (same seed)."""
    import torch

    from sparc_stream.dataset import chunk_steps

    steps, valid = chunk_steps(np.array([t]), np.full(len(demo.actions), len(demo.actions)),
                               policy.chunk_size)
    state = torch.from_numpy(np.asarray(demo.state[t], np.float32))[None]
    ids = policy.tokenize([demo.instruction])
    out = []
    with torch.no_grad():
        for frames in (raw, decoded):
            images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[None].float() / 255
            batch = {"images": images, "state": state, "instruction_ids": ids,
                     "actions": torch.from_numpy(np.asarray(demo.actions, np.float32)[steps]),
                     "action_mask": torch.from_numpy(valid)}
            loss = policy.action_loss(batch, generator=torch.Generator().manual_seed(seed))
            chunk = policy.sample(images, state, ids, torch.Generator().manual_seed(seed))
            out.append((float(loss), chunk))
    return out[0][0], out[1][0], float(((out[0][1] - out[1][1]) ** 2).mean())


class _LearnedChecks:
    """What a learned codec is checked for beyond its bytes: the decoder's image is the
    encoder side's own reconstruction, bit for bit; the share of y masked; where the bits
    went (from the decoder's own coding state and symbols)."""

    def __init__(self, loaded, cameras: tuple[str, ...], maps_per_camera: int):
        self.loaded, self.cameras, self.maps_per_camera = loaded, cameras, maps_per_camera
        self.mismatches = 0
        self.mask_ratio: dict[str, list[float]] = {c: [] for c in cameras}
        self.maps: dict[str, list] = {c: [] for c in cameras}
        self.memory: dict[str, Any] = {}

    def reset(self) -> None:
        """A new demo: the stream refreshes, the encoder side's memory starts empty."""
        self.memory = dict.fromkeys(self.cameras)

    def check(self, encoder, decoder, camera: str, image: np.ndarray, state: np.ndarray,
              decoded: np.ndarray, t: int) -> None:
        from codec.allocation import coded_bits

        bits, mask = coded_bits(decoder), decoder.last_state.mask
        # The encoder side's reconstruction, with the memory the stream carries: what the
        # decoder must have produced, bit for bit.
        own, cs = self.loaded.model.reconstruct(image, self.memory[camera], state,
                                                encoder.camera, encoder.mask_ratio)
        self.mismatches += int(not np.array_equal(decoded, own))
        self.memory[camera] = cs.u.unsqueeze(1)
        self.mask_ratio[camera].append(1.0 - float(mask.mean()))
        if t > 0 and len(self.maps[camera]) < self.maps_per_camera:
            self.maps[camera].append((image, decoded, bits.sum(0), mask.mean(0)))


def _summary(rows: list[tuple]) -> dict[str, Any]:
    """Mean figures of observations ``(task, bpp, psnr, psnr at the policy's side, raw
    loss, loss, chunk mse)``."""
    bpp, psnr, psnr_policy, raw_loss, loss, chunk_mse = (
        np.mean(v) for v in list(zip(*rows, strict=True))[1:])
    return {"observations": len(rows), "bpp": float(bpp), "psnr": float(psnr),
            "psnr_policy_input": float(psnr_policy),
            "action_loss": float(loss), "action_loss_raw": float(raw_loss),
            "action_distortion": float(loss - raw_loss), "chunk_mse": float(chunk_mse)}


def evaluate(label: str | None, name: str, options: dict[str, Any], policy,
             files: list[str], args) -> dict[str, Any]:
    """One codec setting over the demos of ``files``; ``label`` None: the model id."""
    from codec.learned import SparcEncoder
    from codec.streams import family
    from sim_client.evaluate import CodecStreams

    cams = tuple(policy.cameras)
    streams = CodecStreams(name, options, cams)
    first = streams.encoders[cams[0]]
    learned = (_LearnedChecks(first.loaded, cams, args.maps_per_camera)
               if isinstance(first, SparcEncoder) else None)
    per_cam: dict[str, dict[str, list[float]]] = {c: {"bpp": [], "psnr": []} for c in cams}
    rows: list[tuple] = []  # per observation: task, bpp, psnr, policy psnr, losses, chunk mse
    side = policy.config.input_size
    for e, demo in enumerate(_demos(files, args.max_demos)):
        streams.reset()
        if learned is not None:
            learned.reset()
        for t in range(0, len(demo.actions), args.spacing):
            state = np.asarray(demo.state[t], np.float32)
            raw, decoded = [], []
            for c in cams:
                image = demo.images[c][t]
                out, bpp = streams.code(c, image, state)
                if learned is not None:
                    learned.check(streams.encoders[c], streams.decoders[c], c, image, state,
                                  out, t)
                per_cam[c]["bpp"].append(bpp)
                per_cam[c]["psnr"].append(_psnr(image, out))
                raw.append(image)
                decoded.append(out)
            rows.append((demo.task, np.mean([per_cam[c]["bpp"][-1] for c in cams]),
                         np.mean([per_cam[c]["psnr"][-1] for c in cams]),
                         np.mean([_psnr_policy(r, d, side)
                                  for r, d in zip(raw, decoded, strict=True)]),
                         *_policy_figures(policy, raw, decoded, demo, t, seed=1000 * e + t)))
    if not rows:
        raise ConfigError(f"--frames {files}: no observations to evaluate")
    loaded = learned.loaded if learned is not None else None
    result = {
        "label": label or first.model_id, "codec": first.codec_id, "options": options,
        "family": family(name, options), "learned": loaded is not None,
        "model": str(options.get("weights") or first.model_id) if loaded else None,
        "model_id": first.model_id, "weights_hash": first.weights_hash,
        "selector_trained": (bool(loaded.manifest.get("selector_trained", False))
                             if loaded else None),
        "bpp_per_camera": {c: float(np.mean(v["bpp"])) for c, v in per_cam.items()},
        "psnr_per_camera": {c: float(np.mean(v["psnr"])) for c, v in per_cam.items()},
        "mask_ratio_per_camera": ({c: float(np.mean(v)) for c, v in learned.mask_ratio.items()}
                                  if learned else None),
        "decode_mismatches": learned.mismatches if learned else None,
        **_summary(rows),
        "per_task": {task: _summary([r for r in rows if r[0] == task])
                     for task in sorted({r[0] for r in rows})},
    }
    if args.maps and learned is not None:
        _save_maps(args.maps, first.model_id, learned.maps)
    return result


def evaluate_model(name: str, policy, files: list[str], args) -> dict[str, Any]:
    """The learned codec with weights ``name`` (a zoo name or .safetensors)."""
    return evaluate(None, "sparc", {"weights": str(name)}, policy, files, args)


def _save_maps(directory: pathlib.Path, model_id: str, maps: dict[str, list]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    for cam, items in maps.items():
        for i, (raw, out, bits, kept) in enumerate(items):
            fig, axes = plt.subplots(1, 4, figsize=(12, 3.2))
            axes[0].imshow(raw)
            axes[0].set_title("raw")
            axes[1].imshow(out)
            axes[1].set_title("decoded")
            im = axes[2].imshow(bits, cmap="magma")
            axes[2].set_title(f"bits per position ({bits.sum():.0f} total)")
            fig.colorbar(im, ax=axes[2], fraction=0.046)
            im = axes[3].imshow(kept, cmap="viridis", vmin=0, vmax=1)
            axes[3].set_title("share of channels sent")
            fig.colorbar(im, ax=axes[3], fraction=0.046)
            for ax in axes:
                ax.axis("off")
            fig.suptitle(f"{model_id} · {cam}")
            fig.tight_layout()
            fig.savefig(directory / f"{model_id}_{cam}_{i}.png", dpi=90)
            plt.close(fig)


def _bpp_tick(value: float, _pos=None) -> str:
    """Log-axis tick labels 0.01, 0.02, 0.05, 0.1 ...: plain numbers, a few per decade."""
    if value <= 0:
        return ""
    mantissa = value / 10 ** np.floor(np.log10(value))
    return f"{value:g}" if round(mantissa) in (1, 2, 5) else ""


def _plot(results: list[dict[str, Any]], path: pathlib.Path) -> None:
    """One row per task: bpp (log) against PSNR and against action distortion, one line
    per family (ladder) through its settings in order of bpp; learned solid, classical
    dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({task for r in results for task in r["per_task"]})
    families = sorted({r["family"] for r in results})
    colours = {f: plt.get_cmap("tab10" if len(families) <= 10 else "tab20")(i)
               for i, f in enumerate(families)}
    fig, axes = plt.subplots(len(tasks), 2, figsize=(11, 3.6 * len(tasks) + 0.4),
                             squeeze=False, layout="constrained")
    for row, task in zip(axes, tasks, strict=True):
        for fam in families:
            pts = sorted((r["per_task"][task] for r in results
                          if r["family"] == fam and task in r["per_task"]),
                         key=lambda p: p["bpp"])
            learned = any(r["learned"] for r in results if r["family"] == fam)
            style = {"marker": "o" if learned else "s", "linestyle": "-" if learned else "--",
                     "color": colours[fam], "label": fam, "markersize": 5}
            x = [p["bpp"] for p in pts]
            row[0].plot(x, [p["psnr"] for p in pts], **style)
            row[1].plot(x, [p["action_distortion"] for p in pts], **style)
        row[0].set_ylabel("PSNR (dB)")
        row[1].set_ylabel("action loss, decoded - raw")
        row[1].axhline(0.0, color="grey", linewidth=0.8)
        for ax in row:
            ax.set_title(task)
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(_bpp_tick)
            ax.xaxis.set_minor_formatter(_bpp_tick)
            ax.set_xlabel("bpp (coded image, mean over cameras)")
            ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=9, title="codec")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _line(r: dict[str, Any]) -> str:
    mask = (f"{np.mean(list(r['mask_ratio_per_camera'].values())):.2f}"
            if r["mask_ratio_per_camera"] is not None else "   -")
    lines = [f"{r['label']:<48} bpp {r['bpp']:.4f} ("
             + "/".join(f"{v:.3f}" for v in r["bpp_per_camera"].values())
             + f")  psnr {r['psnr']:5.2f}  mask {mask}  dist {r['action_distortion']:+.4f}"
             f"  chunk {r['chunk_mse']:.4f}"]
    lines += [f"    {task:<14} bpp {p['bpp']:.4f}  psnr {p['psnr']:5.2f}  "
              f"dist {p['action_distortion']:+.4f}  chunk {p['chunk_mse']:.4f}  "
              f"({p['observations']} obs)" for task, p in r["per_task"].items()]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import torch

    from server.policy import load_policy

    if args.spacing < 1:
        raise ConfigError("--spacing must be positive")
    todo = settings(args)
    files = [str(f) for f in expand_patterns(args.frames)]
    missing = [f for f in files if not pathlib.Path(f).exists()]
    if missing:
        raise ConfigError(f"--frames: no such file(s) {missing}; `sparc record` makes them")
    torch.set_num_threads(max(1, args.threads))
    policy = load_policy(args.policy)
    results = []
    for label, name, options in todo:
        r = evaluate(label, name, options, policy, files, args)
        results.append(r)
        print(_line(r), flush=True)
    report = {"policy": str(args.policy), "policy_weights_hash": policy.weights_hash,
              "frames": files, "spacing": args.spacing,
              "argv": [pathlib.Path(sys.argv[0]).name, *sys.argv[1:]], "models": results}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    if args.plot:
        _plot(results, args.plot)
    return 0
