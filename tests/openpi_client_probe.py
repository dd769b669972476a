"""A robot-side client in the openpi-client venv (numpy < 2, no panovla_jax): what a lab's
existing robot code does against our server. Run by tests/test_serving_server.py as

    .venv-openpi/bin/python tests/openpi_client_probe.py --uri ws://127.0.0.1:PORT \
        --observations obs.npz --out replies.npz --report report.json

It connects with ``openpi_client.websocket_client_policy.WebsocketClientPolicy``, reads the
metadata, sends every observation of obs.npz (keys "<i>/images/<camera>", "<i>/pano",
"<i>/state", "<i>/prompt"), then one observation without "state" (expecting the server's error),
then observation 0 again; it writes the returned chunks to replies.npz and the metadata,
timings, error text and openpi's own encoding of :func:`wire_sample` to report.json.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from openpi_client import msgpack_numpy, websocket_client_policy


def wire_sample() -> dict:
    """A message with every kind of value; the test encodes the same one with our protocol."""
    return {
        "actions": np.arange(6, dtype=np.float32).reshape(2, 3),
        "n": np.int64(7),
        "flag": np.bool_(True),
        "text": "h\u00e9llo",
        "nested": {
            "ids": np.array([1, 2], np.int32),
            "list": [1, 2.5, "x"],
            "img": np.zeros((2, 2, 3), np.uint8),
        },
    }


def load_observations(path: str) -> list[dict]:
    arrays = np.load(path)
    observations: dict[int, dict] = {}
    for key in arrays.files:
        index, *names = key.split("/")
        obs = observations.setdefault(int(index), {"images": {}})
        value = arrays[key]
        if names[0] == "images":
            obs["images"][names[1]] = value
        elif names[0] == "prompt":
            obs["prompt"] = str(value[()])
        else:
            obs[names[0]] = value
    return [observations[i] for i in sorted(observations)]


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--uri", required=True)
    p.add_argument("--observations", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--report", required=True)
    args = p.parse_args()

    observations = load_observations(args.observations)
    policy = websocket_client_policy.WebsocketClientPolicy(host=args.uri)
    report = {
        "metadata": policy.get_server_metadata(),
        "numpy": np.__version__,
        "openpi_packb_hex": msgpack_numpy.packb(wire_sample()).hex(),
        "replies": [],
    }
    chunks = {}
    for i, obs in enumerate(observations):
        reply = policy.infer(obs)
        chunks[f"{i}/actions"] = reply["actions"]
        report["replies"].append(
            {"server_timing": reply["server_timing"], "policy_timing": reply["policy_timing"]}
        )
    bad = {k: v for k, v in observations[0].items() if k != "state"}
    try:
        policy.infer(bad)
        report["error"] = None
    except RuntimeError as e:  # openpi's client raises the server's text reply
        report["error"] = str(e)
    chunks["after_error/actions"] = policy.infer(observations[0])["actions"]
    np.savez(args.out, **chunks)
    with open(args.report, "w") as f:
        json.dump(report, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
