"""Serving latency: one client over loopback, beside the in-process sampler it wraps.

    python -m experiments.bench_serving --checkpoint DIR [--requests 100] [--out FILE.json]
    python -m experiments.bench_serving --config panovla [--tokenizer FILE] ...   # random weights

Three figures for one observation (batch 1), each over ``--requests`` timed calls after
``--warmup`` untimed ones (the sampler is compiled before either):

- ``sample_actions``: the jitted KV-cached sampler on an already-transformed observation,
  blocked on its result (``Policy.sample``): what the device does;
- ``policy_infer``: ``Policy.infer`` in-process: input transforms, sampler, output transform;
- ``loopback``: a request's round trip as the client sees it: msgpack encoding, the websocket
  over 127.0.0.1, decoding and validation, ``Policy.infer`` on the server's worker thread,
  the reply. The server runs in this process on its own thread and event loop (as in
  ``experiments.serve``); the client blocks while it waits, so they hardly compete.

Raw observations are random frames at the model's image sizes (``--raw-image-size`` /
``--raw-pano-height`` send other sizes, which the server resizes). With ``--config`` the model
gets fresh random weights and identity norm stats, and, without ``--tokenizer``, a small
SentencePiece model trained on the spot (every prompt is padded to the model's length, so the
tokenizer does not change the work); ``--image-codec jpeg:95`` gives that policy a trained
run's image round trip (each raw image stored and read back as its dataset did), which a
checkpoint's policy has from its run. Prints a table; ``--out`` writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from data_pipeline.records import DEFAULT_JPEG_CHROMA, IMAGE_FORMATS, JPEG_CHROMAS
from experiments import configs, policies
from panovla_jax import embodiment
from panovla_jax.policy import Policy
from panovla_jax.serving import protocol
from panovla_jax.serving.client import PolicyClient
from panovla_jax.serving.server import PolicyServer, ServerThread


def stats(ms: list[float]) -> dict:
    a = np.asarray(ms, np.float64)
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
        "min": float(a.min()),
        "max": float(a.max()),
        "n": int(a.size),
    }


def raw_observation(rng: np.random.Generator, image_hw, pano_h: int) -> dict:
    return {
        "images": {
            c: rng.integers(0, 256, (*image_hw, 3), dtype=np.uint8)
            for c in embodiment.LOCAL_CAMERAS
        },
        "pano": rng.integers(0, 256, (pano_h, 2 * pano_h, 3), dtype=np.uint8),
        "state": rng.uniform(-0.5, 0.5, embodiment.STATE_DIM).astype(np.float32),
        "prompt": "pick up the object",
    }


def timed(fn, n: int, warmup: int, desc: str, progress: bool) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in tqdm(range(n), desc=desc, disable=not progress, file=sys.stderr):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000.0)
    return out


def run(policy: Policy, *, requests: int, warmup: int, image_hw, pano_h: int,
        progress: bool = True) -> dict:  # fmt: skip
    """The three measurements; returns the JSON report."""
    rng = np.random.default_rng(0)
    obs = raw_observation(rng, image_hw, pano_h)
    compile_s = policy.warmup()[1]
    batch, _ = policy.prepare_batch([obs])
    sample_ms = timed(lambda: policy.sample(batch).block_until_ready(), requests, warmup,
                      "sample_actions", progress)  # fmt: skip
    stages = []  # Policy.infer's own split of each call: input, sample, output (ms)

    def infer():
        stages.append(policy.infer(obs)["policy_timing"])

    infer_ms = timed(infer, requests, warmup, "policy.infer", progress)
    server_infer = []
    with ServerThread(PolicyServer(policy, port=0, metadata=policy.metadata, workers=1)) as srv:
        with PolicyClient(srv.address) as client:

            def request():
                reply = client.infer(obs)
                server_infer.append(reply["server_timing"]["infer_ms"])

            loop_ms = timed(request, requests, warmup, "loopback", progress)
    device = jax.devices()[0]
    report = {
        "device": f"{device.platform}: {device.device_kind}",
        "host": platform.node(),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "config": policy.metadata.get("config"),
        "method": policy.config.method,
        "dtype": policy.config.dtype,
        "num_steps": policy.num_steps,
        "action_horizon": policy.config.action_horizon,
        "model_image_size": list(policy.config.image_size),
        "model_pano_size": list(policy.config.pano_size),
        "raw_image_size": list(image_hw),
        "raw_pano_size": [pano_h, 2 * pano_h],
        "request_bytes": len(protocol.packb(obs)),
        # The raw images' round trip through the training set's codec, if the policy has one.
        "image_codec": policy.metadata.get("image_codec"),
        "compile_s": compile_s,
        "sample_actions_ms": stats(sample_ms),
        "policy_infer_ms": stats(infer_ms),
        # Where Policy.infer's time beyond the sampler goes, p50 of each stage.
        "policy_stages_ms_p50": {
            k: float(np.percentile([t[k] for t in stages[warmup:]], 50))
            for k in ("input_ms", "sample_ms", "output_ms")
        },
        "loopback_ms": stats(loop_ms),
        "server_infer_ms": stats(server_infer[warmup:]),
    }
    report["loopback_overhead_ms_p50"] = (
        report["loopback_ms"]["p50"] - report["sample_actions_ms"]["p50"]
    )
    return report


def _print(report: dict) -> None:
    print(f"{report['method']} ({report['config']}) on {report['device']}, "
          f"{report['num_steps']} flow steps, H={report['action_horizon']}, batch 1, "
          f"request {report['request_bytes'] / 1024:.0f} KiB")  # fmt: skip
    print(f"{'':<16}{'p50 (ms)':>10}{'p99 (ms)':>10}{'mean (ms)':>11}")
    for key in ("sample_actions_ms", "policy_infer_ms", "loopback_ms"):
        s = report[key]
        print(f"{key[:-3]:<16}{s['p50']:>10.2f}{s['p99']:>10.2f}{s['mean']:>11.2f}")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="run directory to serve (as experiments.serve)")
    src.add_argument("--config", help="config name or JSON: random weights")
    p.add_argument("overrides", nargs="*", help="config field=value overrides (with --config)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: newest)")
    p.add_argument("--tokenizer", default=None, help="SentencePiece model")
    p.add_argument("--norm-stats", default=None, help="norm_stats.json (with --checkpoint)")
    p.add_argument("--requests", type=int, default=100, help="timed calls per measurement")
    p.add_argument("--warmup", type=int, default=5, help="untimed calls before timing")
    p.add_argument("--num-steps", type=int, default=10, help="flow integration steps")
    p.add_argument("--raw-image-size", type=int, nargs=2, default=None, metavar=("H", "W"))
    p.add_argument("--raw-pano-height", type=int, default=None)
    p.add_argument("--image-codec", default=None, metavar="FORMAT[:QUALITY[:CHROMA]]",
                   help="with --config: store raw images as FORMAT (jpeg, png) before the "
                   "transforms, as a trained run does (e.g. jpeg:95; chroma 444 unless "
                   "jpeg:95:420)")  # fmt: skip
    p.add_argument("--out", default=None, help="write the report as JSON here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.requests < 2 or args.warmup < 0:
        p.error("--requests must be >= 2 and --warmup >= 0")
    if args.overrides and not args.config:
        p.error("overrides apply to --config only")
    if args.image_codec is not None:
        if not args.config:
            p.error("--image-codec applies to --config only (a checkpoint has its run's codec)")
        args.image_codec = parse_image_codec(p, args.image_codec)
    return args


def parse_image_codec(p: argparse.ArgumentParser, text: str) -> dict:
    """FORMAT[:QUALITY[:CHROMA]] ("jpeg:95", "jpeg:95:420", "png") → {"image_format",
    "jpeg_quality", "jpeg_chroma"}, or a usage error."""
    fmt, _, rest = text.partition(":")
    quality, _, chroma = rest.partition(":")
    chroma = chroma or DEFAULT_JPEG_CHROMA
    try:
        q = int(quality) if quality else 95
    except ValueError:
        q = -1
    if not policies.known_image_codec(fmt, q, chroma):
        p.error(f"--image-codec must be FORMAT[:QUALITY[:CHROMA]] with FORMAT one of "
                f"{', '.join(IMAGE_FORMATS)}, QUALITY 1-100 and CHROMA one of "
                f"{', '.join(JPEG_CHROMAS)}, got {text!r}")  # fmt: skip
    return {"image_format": fmt, "jpeg_quality": q, "jpeg_chroma": chroma}


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        if args.checkpoint:
            policy = policies.load_policy(
                args.checkpoint,
                step=args.step,
                tokenizer=args.tokenizer,
                norm_stats=args.norm_stats,
                num_steps=args.num_steps,
            )
        else:
            policy = policies.fresh_policy(
                args.config,
                args.overrides,
                args.tokenizer,
                args.num_steps,
                image_codec=args.image_codec,
            )
    except (configs.ConfigError, FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    image_hw = tuple(args.raw_image_size or policy.config.image_size)
    pano_h = args.raw_pano_height or policy.config.pano_size[0]
    report = run(policy, requests=args.requests, warmup=args.warmup, image_hw=image_hw,
                 pano_h=pano_h, progress=not args.no_progress)  # fmt: skip
    _print(report)
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
