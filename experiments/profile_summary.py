"""Where device time goes: a short text summary of a `jax.profiler.trace` directory.

    python -m experiments.profile_summary TRACE_DIR [--top 25]

For every device plane of the newest `*.xplane.pb` under TRACE_DIR: per trace line (XLA modules,
XLA ops, CUDA streams) the number of events, their summed time and the wall span they cover;
then the ops (or kernels) with the most summed time, with their share, a coarse category
(matmul, attention, convolution, copy/slice, other fusion) and the start of the op's HLO text
where the trace records it. A summed device time far under the span of a module run means the
device waited (launch- or host-bound); copies and slices near the top mean bytes moved that the
model does not need.
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import sys

# Name fragments -> category, first match wins (kernel and HLO op names, lower-cased).
_CATEGORIES = (
    ("attention", ("cudnn", "fmha", "flash", "sdpa", "dot_product_attention")),
    ("matmul", ("gemm", "cublas", "nvjet", "dot", "matmul", "xmma", "cutlass")),
    ("convolution", ("conv",)),
    (
        "copy/slice",
        (
            "copy",
            "dynamic-slice",
            "dynamic_slice",
            "dynamic-update-slice",
            "transpose",
            "memcpy",
            "memset",
            "slice",
        ),
    ),
    ("reduce/fusion", ("fusion", "reduce", "loop_", "input_", "triton")),
)


def category(name: str) -> str:
    low = name.lower()
    for cat, keys in _CATEGORIES:
        if any(k in low for k in keys):
            return cat
    return "other"


def newest_xplane(trace_dir: str) -> str:
    paths = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if not paths:
        raise FileNotFoundError(f"no *.xplane.pb under {trace_dir!r}")
    return max(paths, key=os.path.getmtime)


def _stat(event, key: str) -> str:
    try:
        for k, v in event.stats:
            if k == key:
                return str(v)
    except (TypeError, ValueError):
        pass
    return ""


def summarize(trace_dir: str, top: int = 25) -> str:
    """The summary text of the newest trace under trace_dir."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(newest_xplane(trace_dir))
    out = []
    for plane in data.planes:
        if not plane.name.startswith("/device:"):
            continue
        out.append(f"== {plane.name}")
        by_name: dict[str, list] = collections.defaultdict(lambda: [0, 0.0, ""])
        kernels: dict[str, list] = collections.defaultdict(lambda: [0, 0.0, ""])
        for line in plane.lines:
            events = list(line.events)
            if not events:
                continue
            total = sum(e.duration_ns for e in events) / 1e6
            span = (
                max(e.start_ns + e.duration_ns for e in events) - min(e.start_ns for e in events)
            ) / 1e6
            out.append(
                f"  line {line.name!r}: {len(events)} events, {total:.2f} ms summed, "
                f"{span:.2f} ms span"
            )
            target = by_name if line.name == "XLA Ops" else None
            if line.name.startswith("Stream"):
                target = kernels
            if target is None:
                continue
            for e in events:
                entry = target[e.name]
                entry[0] += 1
                entry[1] += e.duration_ns / 1e6
                if not entry[2]:
                    entry[2] = _stat(e, "long_name") or _stat(e, "hlo_op")
        for title, table in (("XLA ops", by_name), ("kernels", kernels)):
            if not table:
                continue
            total = sum(v[1] for v in table.values()) or 1.0
            cats: dict[str, float] = collections.defaultdict(float)
            for name, (_, ms, _) in table.items():
                cats[category(name)] += ms
            out.append(
                f"  {title} by category: "
                + ", ".join(
                    f"{c} {ms:.1f} ms ({100 * ms / total:.0f}%)"
                    for c, ms in sorted(cats.items(), key=lambda kv: -kv[1])
                )
            )
            out.append(f"  top {title} (count, summed ms, share):")
            for name, (n, ms, text) in sorted(table.items(), key=lambda kv: -kv[1][1])[:top]:
                hint = f"  | {text[:140]}" if text and text != name else ""
                out.append(f"    {ms:9.2f} ms {100 * ms / total:5.1f}% x{n:<5d} {name[:90]}{hint}")
    return "\n".join(out) if out else "no device planes in the trace"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("trace_dir")
    p.add_argument("--top", type=int, default=25)
    args = p.parse_args(argv)
    try:
        print(summarize(args.trace_dir, args.top))
    except FileNotFoundError as e:
        print(e, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
