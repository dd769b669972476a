"""The entry points end to end: `experiments.serve` as its own process on loopback, a short
closed-loop episode of the simulated robot over the socket (`experiments.run_robot --sim`), the
dry-run hardware adapter, and the serving benchmark; and serve's transform is training's."""

from __future__ import annotations

import http.client
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from data_pipeline.records import roundtrip_image
from data_pipeline.transforms import InputTransform, load_prompt_tokenizer, to_model_range
from experiments import bench_serving, policies, run_robot, serve
from panovla_jax import embodiment
from panovla_jax.serving.client import PolicyClient

sys.path.insert(0, str(Path(__file__).parent))
import serving_support as support  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
H = support.MODEL.action_horizon


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    cfg = support.train_config(tokenizer=support.make_tokenizer(root))
    return support.write_checkpoint(
        root / "run", cfg, support.random_params(support.MODEL), support.norm_stats(), step=5
    )


@pytest.fixture(scope="module")
def local_policy(run_dir):
    pol = policies.load_policy(str(run_dir))
    pol.warmup()
    return pol


@pytest.fixture(scope="module")
def served(run_dir, request):
    """`python -m experiments.serve --checkpoint RUN --port 0` until the module is done."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.serve", "--checkpoint", str(run_dir), "--port", "0"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    request.getfixturevalue("local_policy")  # compiles here while the server compiles there
    lines = []
    deadline = time.monotonic() + 180
    address = None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("serving on "):
            address = line.split()[2]
            break
    if address is None:
        proc.kill()
        pytest.fail(f"serve did not start:\n{''.join(lines)}\n{proc.stderr.read()[-3000:]}")
    yield {"address": address, "startup": "".join(lines), "proc": proc}
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "server stopped" in out


def test_serve_cli_loads_the_run_and_answers(served, local_policy):
    assert "step 5" in served["startup"] and "norm stats: checkpoint" in served["startup"]
    port = int(served["address"].rsplit(":", 1)[1])
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", "/healthz")
    assert conn.getresponse().status == 200
    conn.close()
    obs = support.raw_observation(4)
    with PolicyClient(served["address"]) as client:
        assert client.metadata["step"] == 5 and client.metadata["action_horizon"] == H
        assert client.metadata["config"] == "serving_tiny"
        reply = client.infer(obs)
    # The server process and the policy loaded here from the same run agree.
    np.testing.assert_allclose(reply["actions"], local_policy.infer(obs)["actions"],
                               rtol=1e-5, atol=1e-5)  # fmt: skip


def test_run_robot_drives_the_simulated_robot_over_the_socket(served, tmp_path, capsys):
    pytest.importorskip("sim.env")
    from sim.tasks import get_task

    out = tmp_path / "report.json"
    argv = ["--server", served["address"], "--sim", "move_pen", "--max-steps", "6",
            "--steps-per-chunk", "3", "--no-progress", "--json-out", str(out)]  # fmt: skip
    assert run_robot.main(argv) == 0
    report = json.loads(out.read_text())
    assert report["loop"]["steps"] == 6 and report["loop"]["chunks"] == 2
    stages = get_task("move_pen").stages
    assert [s["stage"] for s in report["stages"]] == list(stages)
    assert all(isinstance(s["done"], bool) for s in report["stages"])
    printed = capsys.readouterr().out
    assert f"stage 1/{len(stages)} {stages[0]}" in printed and "success:" in printed


def test_dry_run_logs_every_base_and_arm_command(served, caplog):
    caplog.set_level(logging.INFO, logger="run_robot.dry_run")
    argv = ["--server", served["address"], "--dry-run", "--prompt", "wipe the table",
            "--max-steps", "4", "--steps-per-chunk", "2", "--no-progress"]  # fmt: skip
    assert run_robot.main(argv) == 0
    messages = [r.getMessage() for r in caplog.records if r.name == "run_robot.dry_run"]
    base = [m for m in messages if m.startswith("base")]
    arms = [m for m in messages if m.startswith("arm")]
    grips = [m for m in messages if m.startswith("grip")]
    # 4 actions, then the loop's closing safe stop: zero base velocity, each arm held.
    assert len(base) == 5 and len(arms) == 10 and len(grips) == 10
    assert "v_x=" in base[0] and "omega=" in base[0]
    assert base[-1] == "base  v_x=+0.000 m/s v_y=+0.000 m/s omega=+0.000 rad/s"
    assert sum(m.split()[1] == "left" for m in arms) == 5


def test_chunks_longer_than_the_servers_are_refused(served, capsys):
    argv = ["--server", served["address"], "--dry-run", "--prompt", "x",
            "--steps-per-chunk", str(H + 1)]  # fmt: skip
    assert run_robot.main(argv) == 2
    assert f"exceeds the server's chunk length {H}" in capsys.readouterr().err


def test_serving_applies_the_training_input_transform(local_policy):
    """Serve's input transform is the loader's InputTransform (no augmentation) on the frame."""
    model = support.MODEL
    training = InputTransform(
        norm_stats=support.norm_stats(),
        image_size=model.image_size,
        pano_size=model.pano_size,
        model_action_dim=model.action_dim,
        tokenizer=load_prompt_tokenizer(
            local_policy.metadata["tokenizer_source"], model.max_token_len
        ),
    )
    raw = support.raw_observation(3, image_hw=(50, 70), pano_h=24)
    frame = {"images": raw["images"], "pano": raw["pano"], "state": raw["state"],
             "instruction": raw["prompt"]}  # fmt: skip
    want = training(frame)["observation"]
    got = local_policy._input_transform(raw)
    # The policy's pixels stay uint8 until its sampler maps them on the device.
    for cam in embodiment.LOCAL_CAMERAS:
        assert got["images"][cam].dtype == np.uint8
        np.testing.assert_array_equal(to_model_range(got["images"][cam]), want["images"][cam])
        assert bool(got["image_masks"][cam])
    np.testing.assert_array_equal(to_model_range(got["pano"]), want["pano"])
    for key in ("state", "tokenized_prompt", "tokenized_prompt_mask"):
        np.testing.assert_array_equal(got[key], want[key])


def test_serve_without_a_tokenizer_says_what_to_pass(tmp_path, capsys):
    run = support.write_checkpoint(
        tmp_path / "run", support.train_config(), support.random_params(support.MODEL),
        support.norm_stats(),
    )  # fmt: skip
    assert serve.main(["--checkpoint", str(run), "--port", "0"]) == 1
    assert "--tokenizer" in capsys.readouterr().err


def test_bench_serving_reports_latencies(run_dir, local_policy, tmp_path):
    out = tmp_path / "bench.json"
    argv = ["--checkpoint", str(run_dir), "--requests", "5", "--warmup", "1", "--out", str(out),
            "--no-progress"]  # fmt: skip
    assert bench_serving.main(argv) == 0
    report = json.loads(out.read_text())
    for key in ("sample_actions_ms", "policy_infer_ms", "loopback_ms"):
        assert report[key]["n"] == 5 and 0 < report[key]["p50"] <= report[key]["p99"]
    # Each round trip contains its own server-side inference, so the client's order statistics
    # bound the server's; comparing with separately timed sample_actions would be noise on a CPU.
    assert report["server_infer_ms"]["n"] == 5
    for stat in ("min", "p50", "p99"):
        assert report["loopback_ms"][stat] >= report["server_infer_ms"][stat]
    assert report["num_steps"] == local_policy.num_steps and report["request_bytes"] > 0


def test_bench_serving_image_codec_option(capsys):
    args = bench_serving.parse_args(["--config", "debug", "--image-codec", "jpeg:90"])
    assert args.image_codec == {"image_format": "jpeg", "jpeg_quality": 90, "jpeg_chroma": "444"}
    old = bench_serving.parse_args(["--config", "debug", "--image-codec", "jpeg:95:420"])
    assert old.image_codec["jpeg_chroma"] == "420"
    png = bench_serving.parse_args(["--config", "debug", "--image-codec", "png"]).image_codec
    assert png["image_format"] == "png"
    for bad in (["--config", "debug", "--image-codec", "jpeg:0"],
                ["--config", "debug", "--image-codec", "webp"],
                ["--config", "debug", "--image-codec", "jpeg:95:411"],
                ["--checkpoint", "runs/x", "--image-codec", "jpeg:95"]):  # fmt: skip
        with pytest.raises(SystemExit) as e:
            bench_serving.parse_args(bad)
        assert e.value.code == 2
    assert "--image-codec" in capsys.readouterr().err
    # The fresh policy stores images as asked: a noise frame comes back changed by the codec.
    codec = {"image_format": "jpeg", "jpeg_quality": 50, "jpeg_chroma": "444"}
    policy = policies.fresh_policy("debug", image_codec=codec)
    assert policy.metadata["image_codec"] == codec
    obs = bench_serving.raw_observation(
        np.random.default_rng(0), policy.config.image_size, policy.config.pano_size[0]
    )
    batch, _ = policy.prepare_batch([obs])
    raw = obs["images"]["front"]
    stored = roundtrip_image(raw, "jpeg", 50)
    assert not np.array_equal(stored, raw)  # noise does not survive JPEG at q50 unchanged
    # The model's pixels are the stored image's, at the raw size the model takes.
    np.testing.assert_array_equal(np.asarray(batch.images["front"][0]), stored)


def test_serve_images_as_stored_reaches_the_policy(monkeypatch, capsys):
    seen = {}

    def refuse(checkpoint, **kwargs):
        seen.update(kwargs)
        raise policies.PolicyError("stop here")

    monkeypatch.setattr(policies, "load_policy", refuse)
    assert serve.main(["--checkpoint", "runs/none", "--images-as-stored"]) == 1
    assert seen["images_as_stored"] is True and "stop here" in capsys.readouterr().err
    assert serve.main(["--checkpoint", "runs/none"]) == 1 and seen["images_as_stored"] is False
