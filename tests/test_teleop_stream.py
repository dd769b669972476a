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


def _write_lines(path, recording, edit=None):
    """The recording saved as plain JSON Lines, with ``edit(lines)`` applied to its text lines."""
    st.save_recording(path, recording)
    lines = path.read_text().splitlines()
    if edit is not None:
        edit(lines)
    path.write_text("\n".join(lines) + "\n")
    return path


def _stamp(lineno, value):
    def edit(lines):
        msg = json.loads(lines[lineno - 1])
        msg["t"] = value
        lines[lineno - 1] = json.dumps(msg)

    return edit


def test_every_malformed_file_is_a_file_line_error(tmp_path, recording):
    good = st.save_recording(tmp_path / "good.jsonl.gz", recording)
    cases = {}
    data = good.read_bytes()
    (tmp_path / "truncated.jsonl.gz").write_bytes(data[: len(data) // 2])
    cases["truncated.jsonl.gz"] = r"truncated\.jsonl\.gz:\d+: the gzip stream ends early"
    plain = st.save_recording(tmp_path / "plain.jsonl", recording)
    (tmp_path / "fake.jsonl.gz").write_bytes(plain.read_bytes())
    cases["fake.jsonl.gz"] = r"fake\.jsonl\.gz:1: not a gzip file"
    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0xFF
    (tmp_path / "flipped.jsonl.gz").write_bytes(bytes(flipped))
    cases["flipped.jsonl.gz"] = r"flipped\.jsonl\.gz:\d+: (corrupt gzip data|not UTF-8|not JSON)"
    raw = plain.read_bytes().split(b"\n")
    raw[5] = raw[5][:20] + b"\xff\xfe" + raw[5][20:]
    (tmp_path / "latin.jsonl").write_bytes(b"\n".join(raw))
    cases["latin.jsonl"] = r"latin\.jsonl:6: not UTF-8 text \(byte 20 of the line is 0xff\)"
    _write_lines(tmp_path / "nan_first.jsonl", recording, _stamp(2, float("nan")))
    cases["nan_first.jsonl"] = r"nan_first\.jsonl:2: timestamp 't' is nan"
    _write_lines(tmp_path / "inf.jsonl", recording, _stamp(40, float("inf")))
    cases["inf.jsonl"] = r"inf\.jsonl:40: timestamp 't' is inf"
    t_prev = recording.frames[28].timestamp
    _write_lines(tmp_path / "future.jsonl", recording, _stamp(31, t_prev + 120.0))
    cases["future.jsonl"] = r"future\.jsonl:31: timestamp .* is 120\.\d s after .*far-future"
    header_line = plain.read_text().splitlines()[0]
    (tmp_path / "header.jsonl").write_text(header_line + "\n")
    cases["header.jsonl"] = r"header\.jsonl:2: no frames after the header"
    (tmp_path / "empty.jsonl").write_bytes(b"")
    cases["empty.jsonl"] = r"empty\.jsonl:1: empty file"
    for name, pattern in cases.items():
        with pytest.raises(st.StreamFormatError, match=pattern):
            st.load_recording(tmp_path / name)


def test_usable_oddities_are_warnings_naming_the_line(tmp_path, recording, caplog):
    t = [f.timestamp for f in recording.frames]
    path = _write_lines(tmp_path / "odd.jsonl", recording, _stamp(21, t[17]))  # goes back
    rec = st.load_recording(path)
    assert len(rec.warnings) == 1 and "odd.jsonl:21: timestamp goes back" in rec.warnings[0]
    assert "odd.jsonl:21" in caplog.text


def test_replay_of_non_finite_stamps_always_ends(recording):
    frames = list(recording.frames)
    frames[0] = frames[0].replace(timestamp=float("nan"))
    frames[7] = frames[7].replace(timestamp=float("inf"))
    ticks = list(st.RecordedSource(st.TrackerRecording(frames)).ticks(25.0))
    assert 0 < len(ticks) < 10 * len(frames)
    assert sum(len(f) for _, f in ticks) == len(frames)
    all_nan = [f.replace(timestamp=float("nan")) for f in recording.frames[:5]]
    ticks = list(st.RecordedSource(st.TrackerRecording(all_nan)).ticks(25.0))
    assert sum(len(f) for _, f in ticks) == 5
