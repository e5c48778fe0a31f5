"""Ground-link codec: round trips, size bound, loss/reorder/duplicate accounting, garbage."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.core.types import Box, FrameResult, Pose
from onboard.wire import (
    MAX_DATAGRAM_BYTES,
    PREVIEW_FRAGMENT_BYTES,
    PreviewMessage,
    ResultMessage,
    StatusMessage,
    WireDecoder,
    WireEncoder,
    encode_result,
    result_message,
)

# realistic magnitudes (pixels, metres, degrees); any double would not fit 8 boxes in 1200 bytes
finite = st.floats(min_value=-1e5, max_value=1e5, allow_nan=False, allow_infinity=False).map(
    lambda v: round(v, 3)
)
box = st.tuples(finite, finite, finite, finite)

results = st.builds(
    ResultMessage,
    frame=st.integers(0, 2**40),
    t_us=st.integers(0, 2**62),
    prev_from_cur=st.none() | st.tuples(*[finite] * 9),
    track=st.none() | box,
    score=st.none() | finite,
    window=st.none() | box,
    objects=st.lists(box, max_size=8).map(tuple),
    ms=finite,
    status=st.text(max_size=60),
    height_m=st.none() | finite,
    yaw_rad=st.none() | finite,
    lat_deg=st.none() | finite,
    lon_deg=st.none() | finite,
    budget_flags=st.lists(st.sampled_from(["segment_skipped", "refine_skipped"]), max_size=2).map(tuple),
    latency_ms=st.none() | finite,
)

statuses = st.builds(
    StatusMessage,
    t_us=st.integers(0, 2**62),
    fps=finite,
    budget_misses=st.integers(0, 2**31),
    dropped_frames=st.integers(0, 2**31),
    log_state=st.sampled_from(["recording", "off", "stopped: disk below floor"]),
    log_alarm=st.booleans(),
    log_dropped=st.integers(0, 2**31),
)


@settings(max_examples=150, deadline=None)
@given(results)
def test_result_round_trip(msg):
    enc, dec = WireEncoder(), WireDecoder()
    data = enc.result(msg)
    assert len(data) <= MAX_DATAGRAM_BYTES
    (out,) = dec.feed(data)
    assert out == msg
    assert dec.stats.bad == 0


@settings(max_examples=60, deadline=None)
@given(statuses)
def test_status_round_trip(msg):
    (out,) = WireDecoder().feed(WireEncoder().status(msg))
    assert out == msg


@settings(max_examples=40, deadline=None)
@given(st.binary(max_size=20_000), st.integers(0, 2**32 - 1), st.integers(0, 2**50))
def test_preview_round_trip(jpeg, frame, t_us):
    frags = WireEncoder().preview(PreviewMessage(frame=frame, t_us=t_us, jpeg=jpeg))
    assert all(len(f) <= MAX_DATAGRAM_BYTES for f in frags)
    assert len(frags) == max(1, -(-len(jpeg) // PREVIEW_FRAGMENT_BYTES))
    dec = WireDecoder()
    out = [m for f in reversed(frags) for m in dec.feed(f)]  # any fragment order
    assert out == [PreviewMessage(frame=frame, t_us=t_us, jpeg=jpeg)]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=1500))
def test_random_bytes_never_raise(data):
    dec = WireDecoder()
    assert dec.feed(data) == []
    assert dec.stats.bad == 1


@settings(max_examples=200, deadline=None)
@given(results, st.data())
def test_corrupted_datagram_is_counted_not_decoded(msg, data):
    raw = bytearray(WireEncoder().result(msg))
    i = data.draw(st.integers(0, len(raw) - 1))
    raw[i] ^= data.draw(st.integers(1, 255))
    dec = WireDecoder()
    assert dec.feed(bytes(raw)) == []
    assert dec.stats.bad == 1


def test_many_objects_are_cut_to_fit_and_counted():
    objects = tuple((float(i) + 0.25, 2.5, 10.75, 12.125) for i in range(400))
    msg = ResultMessage(
        frame=3, t_us=10, prev_from_cur=None, track=None, score=None, window=None,
        objects=objects, ms=1.0, status="ok",
    )
    data = encode_result(msg, 0)
    assert len(data) <= MAX_DATAGRAM_BYTES
    (out,) = WireDecoder().feed(data)
    assert 10 < len(out.objects) < 400
    assert out.objects == objects[: len(out.objects)]
    assert out.objects_dropped == 400 - len(out.objects)


def test_long_status_is_truncated_to_fit():
    msg = ResultMessage(
        frame=1, t_us=1, prev_from_cur=None, track=None, score=None, window=None,
        objects=(), ms=0.0, status="stale attitude; " * 200,
    )
    data = encode_result(msg, 0)
    assert len(data) <= MAX_DATAGRAM_BYTES
    (out,) = WireDecoder().feed(data)
    assert out.status.startswith("stale attitude; ") and out.status.endswith("...")


def test_result_message_from_frame_result():
    pose = Pose(t_us=5, north_m=1.0, east_m=2.0, height_m=12.5, roll_rad=0, pitch_rad=0, yaw_rad=0.3)
    r = FrameResult(
        frame=7, t_us=5, prev_from_cur=tuple(float(v) for v in range(9)), track=Box(1, 2, 3, 4),
        score=0.812345, window=Box(0, 0, 6, 8), objects=(Box(5, 6, 7, 8),), ms=3.21,
        status="ok", pose=pose,
    )
    m = result_message(r, lat_deg=47.1, lon_deg=8.5, budget_flags=("segment_skipped",), latency_ms=40.0)
    (out,) = WireDecoder().feed(WireEncoder().result(m))
    assert out.track == (1.0, 2.0, 3.0, 4.0) and out.score == 0.8123
    assert out.height_m == 12.5 and out.yaw_rad == 0.3 and out.lat_deg == 47.1
    assert out.budget_flags == ("segment_skipped",)


def _status(i: int) -> StatusMessage:
    return StatusMessage(t_us=i, fps=15.0, budget_misses=0, dropped_frames=0, log_state="recording", log_alarm=False)


def test_loss_reorder_duplicates_are_counted():
    enc = WireEncoder()
    grams = [enc.status(_status(i)) for i in range(100)]
    rng = random.Random(4)
    dropped = set(rng.sample(range(100), 10))
    link = [g for i, g in enumerate(grams) if i not in dropped]
    # swap 5 disjoint adjacent pairs, duplicate 7 datagrams
    for k in (10, 30, 50, 70, 85):
        link[k], link[k + 1] = link[k + 1], link[k]
    dups = [link[i] for i in (3, 20, 40, 41, 60, 75, 80)]
    link = link + dups
    dec = WireDecoder()
    out = [m for g in link for m in dec.feed(g)]
    assert sorted(m.t_us for m in out) == sorted(set(range(100)) - dropped)
    assert dec.stats.duplicates == 7
    assert dec.stats.lost == 10
    assert 1 <= dec.stats.reordered <= 5
    assert dec.stats.bad == 0


def test_sequence_wraps_without_counting_loss():
    enc = WireEncoder(first_seq=2**32 - 3)
    dec = WireDecoder()
    for i in range(6):
        dec.feed(enc.status(_status(i)))
    assert dec.stats.lost == 0 and dec.stats.duplicates == 0 and dec.stats.restarts == 0


def test_preview_latest_wins_and_buffer_is_bounded():
    enc = WireEncoder()
    jpeg = bytes(range(256)) * 20  # ~5 kB -> 5 fragments
    frames = {f: enc.preview(PreviewMessage(frame=f, t_us=f * 100, jpeg=jpeg)) for f in range(10)}
    dec = WireDecoder(max_previews_in_flight=2)
    # frames 0..5 lose their last fragment: never complete, the buffer stays at most 2 deep
    for f in range(6):
        for g in frames[f][:-1]:
            assert dec.feed(g) == []
        assert len(dec._partial) <= 2
    # frame 8 completes, then old frame 7 arrives whole: ignored, it is older than what we show
    out = [m for g in frames[8] for m in dec.feed(g)]
    assert [m.frame for m in out] == [8]
    assert [m for g in frames[7] for m in dec.feed(g)] == []
    out = [m for g in frames[9] for m in dec.feed(g)]
    assert [m.frame for m in out] == [9] and out[0].jpeg == jpeg
    assert dec.stats.previews == 2
    assert dec.stats.previews_incomplete >= 4


def test_preview_too_large_is_refused():
    with pytest.raises(ValueError, match="fragments"):
        WireEncoder().preview(PreviewMessage(frame=0, t_us=0, jpeg=b"x" * (PREVIEW_FRAGMENT_BYTES * 600)))


@pytest.mark.parametrize("restart_at", ["zero", "random"])
def test_a_restarted_sender_is_heard_at_once_or_within_a_few_datagrams(restart_at):
    # the service numbered from 0 again after a restart: the ground station had seen 0..1785 and
    # dropped the new session as duplicates until it passed 1785 (blind ~1 min); the service now
    # starts from a random number, a jump the receiver takes as a restart at once, and a run of
    # duplicates is taken as one too
    dec = WireDecoder()
    old = WireEncoder()
    for i in range(1786):
        dec.feed(old.status(_status(i)))
    # (a fixed draw: one within 2**20 above the old session's last number reads as loss instead)
    new = WireEncoder() if restart_at == "zero" else WireEncoder(first_seq=0x9E3779B9)
    heard = [len(dec.feed(new.status(_status(i)))) for i in range(100)]
    first = heard.index(1)
    assert dec.stats.restarts == 1
    assert first == (31 if restart_at == "zero" else 0), first
    assert all(heard[first:])
