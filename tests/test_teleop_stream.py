"""Tracker stream: message schema, recording files, replay pacing, live UDP on loopback."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest

from panovla_jax.teleop import stream as st
from panovla_jax.teleop import synthetic


@pytest.fixture(scope="module")
def recording() -> st.TrackerRecording:
    rec = synthetic.generate("calibrate+ready+walk", rate_hz=50.0, seed=3, noise=0.001)
    # Poses of a lost device carry NaN; the files must keep them (safety decides, not the parser).
    lost = rec.frames[10]
    pos = lost.position.copy()
    pos[st.WAIST] = np.nan
    valid = lost.valid.copy()
    valid[st.WAIST] = False
    rec.frames[10] = lost.replace(position=pos, valid=valid)
    return rec


def _same(a: st.TrackerFrame, b: st.TrackerFrame) -> None:
    assert a.timestamp == b.timestamp and a.seq == b.seq
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.position, b.position, equal_nan=True)
    np.testing.assert_allclose(a.orientation, b.orientation)
    np.testing.assert_allclose(a.trigger, b.trigger)
    np.testing.assert_array_equal(a.buttons, b.buttons)


@pytest.mark.parametrize("name", ["tracks.jsonl", "tracks.jsonl.gz"])
def test_recording_file_round_trip(tmp_path, recording, name):
    path = st.save_recording(tmp_path / name, recording)
    back = st.load_recording(path)
    assert back.meta == json.loads(json.dumps(recording.meta))
    assert len(back.frames) == len(recording.frames)
    for a, b in zip(recording.frames, back.frames):
        _same(a, b)
    assert back.frames[10].valid[st.WAIST] == np.False_


def test_bad_file_errors_name_the_line_and_field(tmp_path, recording):
    path = st.save_recording(tmp_path / "t.jsonl", recording)
    lines = path.read_text().splitlines()
    msg = json.loads(lines[3])
    msg["devices"]["headset"]["p"] = [0.0, 1.0]
    lines[3] = json.dumps(msg)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(st.StreamFormatError, match=r"t\.jsonl:4: device 'headset' field 'p'"):
        st.load_recording(path)
    (tmp_path / "x.jsonl").write_text('{"format": "something else"}\n')
    with pytest.raises(st.StreamFormatError, match="not a panovla-teleop-tracks file"):
        st.load_recording(tmp_path / "x.jsonl")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        st.load_recording(tmp_path / "missing.jsonl")


def test_message_defaults_and_validation():
    f = st.message_to_frame({"t": 1.5, "devices": {"waist": {"p": [1, 2, 3], "q": [1, 0, 0, 0]}}})
    assert f.valid.tolist() == [i == st.WAIST for i in range(st.N_DEVICES)]
    assert f.seq == 0 and f.trigger.tolist() == [0.0, 0.0]
    with pytest.raises(st.StreamFormatError, match="unknown device"):
        st.message_to_frame({"t": 0.0, "devices": {"tail": {}}})
    with pytest.raises(st.StreamFormatError, match="field 't' must be a number"):
        st.message_to_frame({"devices": {}})
    with pytest.raises(st.StreamFormatError, match="'buttons' must be an int"):
        st.message_to_frame({"t": 0.0, "devices": {"left_controller": {"buttons": -1}}})


def test_y_up_conversion_maps_forward_and_up():
    # OpenXR: forward is −z, up is +y. Here forward is +x, up is +z.
    p, q = st.from_y_up(np.array([0.0, 1.6, -2.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(p, [2.0, 0.0, 1.6])
    # A 90° yaw to the left in y-up (about +y) is a 90° yaw to the left here (about +z).
    s = np.sqrt(0.5)
    _, q = st.from_y_up(np.zeros(3), np.array([s, 0.0, s, 0.0]))
    np.testing.assert_allclose(q, [s, 0.0, 0.0, s], atol=1e-12)


def test_replay_as_fast_as_possible_delivers_each_frame_once_in_order(recording):
    src = st.RecordedSource(recording)
    got = []
    ticks = 0
    for t, frames in src.ticks(25.0):
        ticks += 1
        assert all(f.timestamp <= t for f in frames)
        got.extend(frames)
    assert [f.seq for f in got] == [f.seq for f in recording.frames]
    assert ticks == pytest.approx(recording.duration * 25.0, abs=2)


def test_replay_at_real_time_is_paced_by_the_clock(recording):
    clock = {"t": 100.0}
    slept = []

    def sleep(dt):
        slept.append(dt)
        clock["t"] += dt

    src = st.RecordedSource(
        recording, realtime=True, speed=2.0, clock=lambda: clock["t"], sleep=sleep
    )
    n = sum(1 for _ in src)
    assert n == len(recording.frames)
    # At speed 2 the replay takes half the recording's duration of (fake) wall time.
    assert clock["t"] - 100.0 == pytest.approx(recording.duration / 2.0, abs=1e-6)


def test_out_of_order_stamps_arrive_after_their_predecessor(recording):
    frames = synthetic.inject_faults(recording.frames, [synthetic.Fault("out_of_order", 1.0)])
    src = st.RecordedSource(st.TrackerRecording(frames))
    got = [f for _, fs in src.ticks(25.0) for f in fs]
    assert [f.seq for f in got] == [f.seq for f in frames]  # replayed as recorded


@pytest.mark.timeout(30)
@pytest.mark.parametrize("fmt", ["json", "msgpack"])
def test_udp_receiver_gets_datagrams_from_loopback(recording, fmt):
    sent = recording.frames[:40]
    with st.UdpReceiver("127.0.0.1", 0) as rx, st.UdpSender(rx.address, fmt=fmt) as tx:
        tx.send_all(sent)
        # A malformed datagram is counted and dropped, not fatal.
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.sendto(b"\x93garbage", rx.address)
        raw.sendto(b'{"t": "soon"}', rx.address)
        raw.close()
        got: list[st.TrackerFrame] = []
        deadline = time.monotonic() + 5.0
        while (len(got) < len(sent) or rx.errors < 2) and time.monotonic() < deadline:
            got.extend(rx.poll())
            time.sleep(0.005)
    assert len(got) == len(sent)
    for a, b in zip(sent, got):
        _same(a, b)
    assert rx.errors == 2 and "field 't' must be a number" in rx.last_error


@pytest.mark.timeout(30)
def test_udp_receiver_recv_times_out_and_restamps(recording):
    with st.UdpReceiver(restamp=True) as rx, st.UdpSender(rx.address, fmt="json") as tx:
        assert rx.recv(timeout=0.05) is None
        before = time.monotonic()
        tx.send(recording.frames[0])
        f = rx.recv(timeout=5.0)
    assert f is not None and f.seq == recording.frames[0].seq
    assert before <= f.timestamp <= time.monotonic()
