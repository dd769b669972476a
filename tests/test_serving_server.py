"""The policy server on loopback: the real openpi-client (its own venv, a separate process) gets
the same chunks as the policy in-process; bad input gets an error reply and the connection
lives on; a client leaving mid-request disturbs nobody; 8 concurrent clients are all served."""

from __future__ import annotations

import http.client
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from panovla_jax import embodiment
from panovla_jax.serving import protocol
from panovla_jax.serving.client import PolicyClient, ServerError, open_connection
from panovla_jax.serving.server import PolicyServer, ServerThread

sys.path.insert(0, str(Path(__file__).parent))
import serving_support as support  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
OPENPI_PYTHON = REPO / ".venv-openpi" / "bin" / "python"
H = support.MODEL.action_horizon


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    pol = support.make_policy(support.make_tokenizer(tmp_path_factory.mktemp("tok")))
    pol.warmup()
    return pol


@pytest.fixture(scope="module")
def server(policy):
    with ServerThread(PolicyServer(policy, port=0, metadata=policy.metadata)) as srv:
        yield srv


@pytest.fixture(scope="module")
def observations():
    sizes = [((36, 28), 20), ((28, 28), 16), ((60, 80), 32)]
    return [support.raw_observation(i, hw, p) for i, (hw, p) in enumerate(sizes)]


@pytest.fixture(scope="module")
def reference(policy, observations):
    return [policy.infer(obs)["actions"] for obs in observations]


def _write_observations(path: Path, observations) -> None:
    flat = {}
    for i, obs in enumerate(observations):
        for cam, img in obs["images"].items():
            flat[f"{i}/images/{cam}"] = img
        flat[f"{i}/pano"] = obs["pano"]
        flat[f"{i}/state"] = obs["state"]
        flat[f"{i}/prompt"] = np.array(obs["prompt"])
    np.savez(path, **flat)


def test_openpi_client_gets_the_in_process_chunks(
    server, policy, observations, reference, tmp_path
):
    if not OPENPI_PYTHON.exists():
        pytest.skip("no .venv-openpi: run `make openpi-client-venv`")
    _write_observations(tmp_path / "obs.npz", observations)
    cmd = [
        str(OPENPI_PYTHON),
        str(REPO / "tests" / "openpi_client_probe.py"),
        "--uri", server.address,
        "--observations", str(tmp_path / "obs.npz"),
        "--out", str(tmp_path / "replies.npz"),
        "--report", str(tmp_path / "report.json"),
    ]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["numpy"].startswith("1."), "the openpi client ran under numpy 1 (its pin)"

    meta = report["metadata"]
    assert meta["action_horizon"] == H
    assert meta["action_dim"] == embodiment.ACTION_DIM
    assert meta["cameras"] == list(embodiment.LOCAL_CAMERAS)
    assert meta["image_size"] == list(support.MODEL.image_size)
    assert meta["observation_keys"] == ["images", "pano", "state", "prompt"]

    replies = np.load(tmp_path / "replies.npz")
    for i, ref in enumerate(reference):
        chunk = replies[f"{i}/actions"]
        assert chunk.dtype == np.float32 and chunk.shape == (H, embodiment.ACTION_DIM)
        np.testing.assert_allclose(chunk, ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(replies["after_error/actions"], reference[0], rtol=1e-6, atol=1e-6)

    timings = [r["server_timing"] for r in report["replies"]]
    assert all(t["infer_ms"] > 0 for t in timings)
    assert "prev_total_ms" not in timings[0] and all("prev_total_ms" in t for t in timings[1:])
    assert all(r["policy_timing"]["sample_ms"] > 0 for r in report["replies"])
    assert "'state'" in report["error"] and "missing" in report["error"]

    # Byte for byte the wire format of openpi_client.msgpack_numpy, both ways.
    openpi_bytes = bytes.fromhex(report["openpi_packb_hex"])
    assert protocol.packb(_wire_sample()) == openpi_bytes
    decoded = protocol.unpackb(openpi_bytes)
    np.testing.assert_array_equal(decoded["actions"], _wire_sample()["actions"])
    assert decoded["n"] == 7 and decoded["n"].dtype == np.int64 and decoded["text"] == "h\u00e9llo"


def _wire_sample() -> dict:
    """The message of openpi_client_probe.wire_sample, built here under numpy 2."""
    return {
        "actions": np.arange(6, dtype=np.float32).reshape(2, 3),
        "n": np.int64(7),
        "flag": np.bool_(True),
        "text": "h\u00e9llo",
        "nested": {"ids": np.array([1, 2], np.int32), "list": [1, 2.5, "x"],
                   "img": np.zeros((2, 2, 3), np.uint8)},
    }  # fmt: skip


def test_health_endpoint_answers_plain_http(server):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("GET", "/healthz")
    response = conn.getresponse()
    assert response.status == 200 and response.read() == b"OK\n"
    conn.close()


def _bad_messages(good: dict):
    def edit(fn):
        obs = {**good, "images": dict(good["images"])}
        fn(obs)
        return protocol.packb(obs)

    nan_state = good["state"].copy()
    nan_state[embodiment.STATE.index("base_y")] = np.nan
    short_array = msgpack.packb(
        {b"__ndarray__": True, b"data": b"\0" * 10, b"dtype": "<f4", b"shape": [17]}
    )
    return [
        ("missing key", edit(lambda o: o.pop("pano")), ["missing", "'pano'"]),
        ("missing camera", edit(lambda o: o["images"].pop("left_wrist")), ["'left_wrist'"]),
        ("wrong shape", edit(lambda o: o.update(state=good["state"][:16])), ["'state'", "(16,)"]),
        (
            "wrong dtype",
            edit(lambda o: o["images"].update(front=good["images"]["front"].astype(np.float32))),
            ["images['front']", "uint8", "float32"],
        ),
        ("not erp", edit(lambda o: o.update(pano=good["pano"][:, :20])), ["'pano'", "2P"]),
        ("NaN", edit(lambda o: o.update(state=nan_state)), ["non-finite", "base_y"]),
        ("prompt type", edit(lambda o: o.update(prompt=b"bytes")), ["'prompt'", "bytes"]),
        ("undecodable", b"\xc1\x00garbage", ["undecodable"]),
        ("trailing bytes", protocol.packb(good) + b"\x01", ["undecodable", "trailing"]),
        ("truncated", protocol.packb(good)[:-5], ["undecodable"]),
        ("short array", short_array, ["undecodable", "needs 68 bytes"]),
        (
            "object dtype",
            msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}),
            ["undecodable", "not allowed"],
        ),
        ("not a map", protocol.packb([1, 2, 3]), ["invalid observation", "map"]),
        ("text frame", "hello", ["undecodable", "text"]),
    ]


def test_bad_input_gets_an_error_and_the_connection_lives_on(server, observations, reference):
    good = observations[0]
    before = server.server.stats.errors
    with PolicyClient(server.address) as client:
        for name, message, expected in _bad_messages(good):
            with pytest.raises(ServerError) as err:
                client.send_raw(message)
            for part in expected:
                assert part in str(err.value), (name, str(err.value))
            # The next good request on the same connection is served, unchanged.
            reply = client.infer(good)
            np.testing.assert_allclose(reply["actions"], reference[0], rtol=1e-6, atol=1e-6)
    assert server.server.stats.errors - before == len(_bad_messages(good))


class _SlowPolicy:
    """The real policy behind a delay, so a request is surely in flight when its client leaves."""

    def __init__(self, policy, delay: float):
        self.policy, self.delay = policy, delay

    def validate(self, obs):
        return self.policy.validate(obs)

    def infer(self, obs):
        time.sleep(self.delay)
        return self.policy.infer(obs)


def test_a_client_leaving_mid_request_disturbs_nobody(policy, observations, reference):
    delay = 2.0
    slow = PolicyServer(_SlowPolicy(policy, delay), port=0, workers=1)
    with ServerThread(slow) as srv:
        leaver = open_connection(srv.address)
        leaver.recv()  # metadata
        leaver.send(protocol.packb(observations[1]))
        time.sleep(0.1)
        # Inference runs off the event loop: the server answers while the request is in flight.
        t0 = time.perf_counter()
        conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
        conn.request("GET", "/healthz")
        assert conn.getresponse().status == 200
        assert time.perf_counter() - t0 < delay - 0.5  # blocked would be >= delay - 0.1
        conn.close()
        leaver.socket.shutdown(socket.SHUT_RDWR)  # gone mid-request, without a closing handshake
        leaver.close()
        with PolicyClient(srv.address) as other:
            reply = other.infer(observations[0])
            np.testing.assert_allclose(reply["actions"], reference[0], rtol=1e-6, atol=1e-6)
        deadline = time.monotonic() + 10
        while srv.server.stats.open_connections and time.monotonic() < deadline:
            time.sleep(0.05)
        stats = srv.server.stats
        assert stats.dropped_replies == 1 and stats.errors == 0 and stats.replies == 1
        assert stats.open_connections == 0
        with PolicyClient(srv.address) as late:  # and the server still accepts connections
            np.testing.assert_allclose(
                late.infer(observations[2])["actions"], reference[2], rtol=1e-6, atol=1e-6
            )


def test_eight_concurrent_clients_all_get_well_formed_replies(server, observations, reference):
    clients, per_client = 8, 6
    latencies, failures = [], []
    lock = threading.Lock()

    def work(k: int):
        try:
            with PolicyClient(server.address) as client:
                for j in range(per_client):
                    i = (k + j) % len(observations)
                    t0 = time.perf_counter()
                    reply = client.infer(observations[i])
                    took = (time.perf_counter() - t0) * 1000
                    actions = reply["actions"]
                    assert actions.dtype == np.float32
                    assert actions.shape == (H, embodiment.ACTION_DIM)
                    assert set(reply["server_timing"]) >= {"infer_ms", "decode_ms"}
                    np.testing.assert_allclose(actions, reference[i], rtol=1e-6, atol=1e-6)
                    with lock:
                        latencies.append(took)
        except Exception as e:  # collected and asserted below, in the test's thread
            with lock:
                failures.append(f"client {k}: {type(e).__name__}: {e}")

    threads = [threading.Thread(target=work, args=(k,)) for k in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    wall = time.perf_counter() - t0
    assert not failures, failures
    assert len(latencies) == clients * per_client
    p50, p99 = np.percentile(latencies, [50, 99])
    print(
        f"\n{clients} clients x {per_client} requests on loopback (tiny model, CPU): "
        f"p50 {p50:.1f} ms, p99 {p99:.1f} ms, {len(latencies) / wall:.1f} requests/s"
    )


def test_metadata_states_the_caps_and_limits_and_no_absolute_path(policy):
    meta = {**policy.metadata, "tokenizer_source": str(REPO / "runs" / "x" / "tokenizer.model")}
    with ServerThread(PolicyServer(policy, port=0, metadata=meta, max_message_bytes=2**20)) as srv:
        with PolicyClient(srv.address) as client:
            got = client.metadata
            reply = client.infer(support.raw_observation(0))
    assert got["tokenizer_source"] == "tokenizer.model"
    assert not [v for v in _strings(got) if v.startswith("/")]
    assert got["max_message_bytes"] == 2**20
    assert (
        got["max_prompt_bytes"] == 2048 and got["max_prompt_tokens"] == support.MODEL.max_token_len
    )
    assert len(got["action_limits"]["lower"]) == embodiment.ACTION_DIM
    assert reply["server_timing"]["clamped_values"] >= 0


def _strings(tree):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from _strings(v)
    elif isinstance(tree, list):
        for v in tree:
            yield from _strings(v)
    elif isinstance(tree, str):
        yield tree


def _latencies_ms(address: str, obs: dict, n: int) -> np.ndarray:
    with PolicyClient(address) as client:
        client.infer(obs)
        took = []
        for _ in range(n):
            t0 = time.perf_counter()
            client.infer(obs, timeout=30)
            took.append((time.perf_counter() - t0) * 1000.0)
    return np.array(took)


def test_no_client_stalls_the_others_with_a_huge_message_or_prompt(policy, observations):
    """A 200 MB message and a 5 MB prompt, each sent every 0.5 s by another process, leave a
    well-formed client's p99 within 2x its idle value. The idle p99 is the larger of one
    measured before and one after (on a shared 2-core machine it alone varies ~2x between
    windows); no request may take half a second (the stalls this guards against took 4-10 s).
    """
    n = 100
    with ServerThread(PolicyServer(policy, port=0)) as srv:
        before = _latencies_ms(srv.address, observations[0], n)
        hostile = subprocess.Popen(
            [sys.executable, str(REPO / "tests" / "hostile_clients.py"), srv.address, "10", "0.5"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            time.sleep(3.0)  # both hostile clients at it (the 200 MB message is being built)
            loaded = _latencies_ms(srv.address, observations[0], n)
            out, err = hostile.communicate(timeout=60)
        finally:
            hostile.kill()
        after = _latencies_ms(srv.address, observations[0], n)
        counts = json.loads(out.strip().splitlines()[-1])
        stats = srv.server.stats
    assert hostile.returncode == 0, err[-2000:]
    assert counts["big"] >= 2 and counts["big_closed"] == counts["big"]
    assert counts["prompt"] >= 2 and counts["prompt_refused"] == counts["prompt"]
    assert stats.errors >= counts["prompt_refused"]
    idle = max(np.percentile(before, 99), np.percentile(after, 99))
    p99 = np.percentile(loaded, 99)
    print(f"third client p99: idle {idle:.1f} ms, under the hostile clients {p99:.1f} ms "
          f"(max {loaded.max():.1f} ms)")  # fmt: skip
    assert loaded.max() < 500.0
    assert p99 <= 2.0 * idle, (idle, p99)


def test_a_dual_fisheye_observation_is_served_like_its_erp(server, policy):
    from panovla_jax.serving.robot_adapter import dry_run_adapter

    obs = dry_run_adapter((28, 28), 24, fisheye=True).read_observation()
    obs["pano"] = np.random.default_rng(3).integers(0, 256, obs["pano"].shape, dtype=np.uint8)
    obs["prompt"] = "move the pen into the cup"
    assert obs["pano"].shape == (2, 24, 24, 3)
    with PolicyClient(server.address) as client:
        assert client.metadata["pano_inputs"] == ["erp", "dual_fisheye"]
        reply = client.infer(obs)
    np.testing.assert_allclose(reply["actions"], policy.infer(obs)["actions"], rtol=1e-6, atol=1e-6)
