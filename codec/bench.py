"""`sparc bench codec`: per-component latency, peak memory, bytes and coded symbols.

The rows of the paper's Table 2: the unmasked backbone (the MS-ILLM row) and
SPARC with the mask selector at fixed mask ratios, at several image sizes, each
the median over repeated encode + decode runs of one stream. Both rows share the
same backbone weights, so the difference is the selector and the masking alone.
Writes JSON (``--json``) and a stacked-bar plot (``--plot``), prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import pathlib
import platform
import statistics

import numpy as np
import torch
from tqdm import tqdm

from codec.baselines.synthetic import synthetic_frame
from codec.learned import SparcDecoder, SparcEncoder
from codec.models import bpp
from codec.sparc import SPARC
from codec.zoo import LoadedModel, _finish, load

log = logging.getLogger(__name__)

ENC_STAGES = ("main_enc_ms", "hyper_enc_ms", "hyper_entropy_enc_ms", "hyper_dec_ms", "mask_ms",
              "entropy_enc_ms")
DEC_STAGES = ("hyper_entropy_dec_ms", "hyper_dec_ms", "mask_ms", "entropy_dec_ms", "main_dec_ms")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="sparc",
                   help="zoo name or .safetensors path of a SPARC model")
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 256], help="square image sizes")
    p.add_argument("--ratios", type=float, nargs="+", default=[0.0, 0.5, 0.9],
                   help="mask ratios of the SPARC rows (fraction of y entries dropped)")
    p.add_argument("--repeats", type=int, default=20, help="timed frames per row (median)")
    p.add_argument("--warmup", type=int, default=3, help="untimed frames per row first")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--frames", type=pathlib.Path, default=None,
                   help="HDF5 demos to take camera frames from (default: synthetic frames)")
    p.add_argument("--json", type=pathlib.Path, default=None, help="write results here")
    p.add_argument("--plot", type=pathlib.Path, default=None, help="write a PNG bar chart here")


def variant(loaded: LoadedModel, selector: bool, temporal: bool) -> LoadedModel:
    """The same weights with or without the selector (without: the paper's unmasked
    MS-ILLM row) and with or without the temporal prior (codec.temporal)."""
    cfg = dataclasses.replace(loaded.model.cfg, use_selector=selector, temporal=temporal)
    model = SPARC(cfg)
    state = {k: v for k, v in loaded.model.state_dict().items()
             if (selector or not k.startswith("selector."))
             and (temporal or not k.startswith("temporal."))}
    model.load_state_dict(state)
    suffix = ("" if selector else "-noselector") + ("" if temporal else "-notemporal")
    return _finish(model, {**loaded.manifest, "model_id": loaded.model_id + suffix})


def _frames(size: int, n: int, source: pathlib.Path | None) -> list[np.ndarray]:
    if source is None:
        return [synthetic_frame(size, size, t=t) for t in range(n)]
    import cv2

    from sparc_stream.dataset import read_demos

    demo = next(iter(read_demos(source)))
    cam = next(iter(demo.images.values()))
    # One frame per executed chunk (8 control steps), as the stream sends them: what a
    # temporal prior is given to predict from.
    picks = [cam[(8 * i) % len(cam)] for i in range(n)]
    return [cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in picks]


def _peak_rss_reset() -> bool:
    try:
        pathlib.Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _rss_kib(field_name: str) -> int:
    for line in pathlib.Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field_name + ":"):
            return int(line.split()[1])
    return 0


def estimated_latent_bytes(loaded: LoadedModel, image: np.ndarray) -> float:
    """The entropy model's own -log2 p of y and z, in bytes: what the coded bytes should match."""
    x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255
    backbone = loaded.model.backbone
    was_training = backbone.training
    backbone.eval()
    try:
        with torch.no_grad():
            out = backbone(x)
    finally:
        backbone.train(was_training)
    n_pix = x.shape[2] * x.shape[3]
    return bpp(out["likelihoods"], n_pix).item() * n_pix / 8


def bench_row(loaded: LoadedModel, size: int, ratio: float | None, frames, warmup: int,
              repeats: int) -> dict:
    enc = SparcEncoder(loaded, mask_ratio=ratio)
    dec = SparcDecoder(loaded, mask_ratio=ratio)
    state = np.zeros(loaded.model.cfg.state_dim, np.float32)
    series: dict[str, list[float]] = {}
    # Unmasked rows code every entry, so their bytes can be held to -log2 p: once per frame,
    # outside the timed encode and decode (the backbone's p: not a temporal model's).
    estimates = (None if ratio or loaded.model.temporal is not None
                 else [estimated_latent_bytes(loaded, f) for f in frames])
    before = _rss_kib("VmRSS")
    can_reset = _peak_rss_reset()
    for i in range(warmup + repeats):
        frame = enc.encode(frames[i % len(frames)], state)
        dec.decode(frame, state)
        if i < warmup:
            continue
        rec = {f"enc.{k}": frame.timings[k] for k in ENC_STAGES}
        rec |= {f"dec.{k}": dec.last_timings[k] for k in DEC_STAGES}
        rec["encode_ms"] = sum(rec[f"enc.{k}"] for k in ENC_STAGES)
        rec["decode_ms"] = sum(rec[f"dec.{k}"] for k in DEC_STAGES)
        rec["total_ms"] = rec["encode_ms"] + rec["decode_ms"]
        rec["entropy_ms"] = rec["enc.entropy_enc_ms"] + rec["dec.entropy_dec_ms"]
        rec["latent_bytes"] = frame.latent_bytes
        rec["payload_bytes"] = len(frame.payload)
        rec["coded_symbols"] = frame.timings["coded_symbols"]
        rec["total_symbols"] = frame.timings["total_symbols"]
        if estimates is not None:
            rec["bytes_vs_estimate"] = frame.latent_bytes / estimates[i % len(frames)]
        for k, v in rec.items():
            series.setdefault(k, []).append(float(v))
    row = {k: statistics.median(v) for k, v in series.items()}
    row["bpp"] = row["latent_bytes"] * 8 / (size * size)
    row["peak_rss_mib"] = (_rss_kib("VmHWM") - before) / 1024 if can_reset else None
    return row


def run_bench(args) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    sparc = load(args.model)
    if sparc.model.selector is None:
        raise SystemExit(f"{args.model} has no mask selector; pass a SPARC model")
    # A model with a temporal prior is timed with and without it, side by side.
    priors = (False, True) if sparc.model.temporal is not None else (False,)
    models = {("backbone" if not sel else "sparc") + ("+temporal" if t else ""):
              variant(sparc, sel, t) for t in priors for sel in (False, True)}
    rows = []
    plan = [(s, name, None) for s in args.sizes for name in models if name.startswith("backbone")]
    plan += [(s, name, r) for s in args.sizes for name in models if name.startswith("sparc")
             for r in args.ratios]
    for size, name, ratio in tqdm(plan, desc="bench codec", unit="row"):
        frames = _frames(size, 8, args.frames)
        row = bench_row(models[name], size, ratio, frames, args.warmup, args.repeats)
        rows.append({"codec": name, "size": size, "mask_ratio": ratio, **row})
    for r in rows:
        base = next(b for b in rows if b["codec"] == "backbone" and b["size"] == r["size"])
        r["entropy_time_vs_backbone"] = r["entropy_ms"] / base["entropy_ms"]
        r["total_time_vs_backbone"] = r["total_ms"] / base["total_ms"]
    return {
        "model": sparc.model_id, "weights_hash": sparc.weights_hash,
        "trained": sparc.manifest.get("trained", True), "threads": torch.get_num_threads(),
        "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
        "frames": str(args.frames) if args.frames else "synthetic",
        "repeats": args.repeats, "rows": rows,
    }


def print_table(result: dict) -> None:
    cols = [("codec", "{:<16}"), ("size", "{:>4}"), ("mask_ratio", "{:>5}"),
            ("enc.main_enc_ms", "{:>7.2f}"), ("dec.main_dec_ms", "{:>7.2f}"),
            ("enc.hyper_enc_ms", "{:>6.2f}"), ("dec.hyper_dec_ms", "{:>6.2f}"),
            ("enc.hyper_entropy_enc_ms", "{:>6.2f}"), ("dec.hyper_entropy_dec_ms", "{:>6.2f}"),
            ("dec.mask_ms", "{:>6.2f}"), ("enc.entropy_enc_ms", "{:>6.2f}"),
            ("dec.entropy_dec_ms", "{:>6.2f}"), ("total_ms", "{:>7.2f}"),
            ("entropy_time_vs_backbone", "{:>5.2f}"), ("latent_bytes", "{:>6.0f}"),
            ("bytes_vs_estimate", "{:>5.3f}"), ("coded_symbols", "{:>6.0f}"),
            ("peak_rss_mib", "{:>6}")]
    heads = ["codec", "size", "ratio", "g_a", "g_s", "h_a", "h_s", "z-enc", "z-dec", "mask",
             "y-enc", "y-dec", "total", "ent×", "bytes", "b/est", "syms", "MiB"]
    print(f"model {result['model']} ({'trained' if result['trained'] else 'untrained'}), "
          f"{result['threads']} threads, medians of {result['repeats']} frames, ms")
    print(f"{heads[0]:<16} " + " ".join(f"{h:>7}" for h in heads[1:]))
    for r in result["rows"]:
        cells = []
        for key, fmt in cols:
            v = r.get(key)
            if v is None:
                cells.append(f"{'-':>7}")
            elif key == "codec":
                cells.append(fmt.format(v))
            elif key == "peak_rss_mib":
                cells.append(f"{v:>7.0f}")
            else:
                cells.append(f"{fmt.format(v):>7}")
        print(" ".join(cells))


def plot(result: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    stages = [f"enc.{s}" for s in ENC_STAGES] + [f"dec.{s}" for s in DEC_STAGES]
    labels = [f"{r['codec']}\n{r['size']}²" + ("" if r["mask_ratio"] is None
                                               else f" r={r['mask_ratio']}") for r in rows]
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows)) + 2, 4.5))
    bottom = np.zeros(len(rows))
    colors = plt.get_cmap("tab20").colors  # 11 stages: tab10 would repeat a colour
    for st, color in zip(stages, colors, strict=False):
        vals = np.array([r[st] for r in rows])
        ax.bar(labels, vals, bottom=bottom, label=st.replace("_ms", ""), color=color)
        bottom += vals
    ax.set_ylabel("median latency per frame (ms)")
    ax.set_title(f"codec latency by component — {result['model']}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # off the bars
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def run(args) -> int:
    result = run_bench(args)
    print_table(result)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        log.info("wrote %s", args.json)
    if args.plot:
        plot(result, args.plot)
        log.info("wrote %s", args.plot)
    return 0
