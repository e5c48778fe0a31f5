"""Pinned behaviour of the ground-link codec that the mutation round found untested (onboard/wire.py)."""

from __future__ import annotations

from onboard.wire import (
    MAX_DATAGRAM_BYTES,
    PreviewMessage,
    ResultMessage,
    StatusMessage,
    WireDecoder,
    WireEncoder,
    _OVERHEAD,
    _json,
    _result_dict,
    encode_result,
)


def _status(i: int, **kw) -> StatusMessage:
    return StatusMessage(t_us=i, fps=15.0, budget_misses=0, dropped_frames=0, log_state="recording",
                         log_alarm=False, **kw)


def test_status_keeps_the_image_width_and_height_apart():
    # the ground scales boxes with these when CAMERA_INFORMATION never came: swapped, a 1280x720
    # camera's boxes land in the wrong place
    dec = WireDecoder()
    (msg,) = dec.feed(WireEncoder().status(_status(1, width_px=1280, height_px=720)))
    assert (msg.width_px, msg.height_px) == (1280, 720)


def test_a_forward_jump_of_over_a_million_is_a_restart_not_loss():
    dec = WireDecoder()
    old = WireEncoder(first_seq=1000)
    for i in range(5):
        dec.feed(old.status(_status(i)))
    new = WireEncoder(first_seq=1004 + (1 << 21))  # 2 M ahead: a restarted sender's random start
    assert len(dec.feed(new.status(_status(99)))) == 1
    assert dec.stats.restarts == 1
    assert dec.stats.lost == 0  # not "2 million datagrams lost"


def test_a_datagram_exactly_the_remembered_window_behind_is_a_late_arrival_not_a_restart():
    enc = WireEncoder()
    grams = [enc.status(_status(i)) for i in range(4098)]
    dec = WireDecoder()
    dec.feed(grams[0])
    for g in grams[2:]:  # seq 1 is held back
        dec.feed(g)
    assert dec.stats.lost == 1
    # seq 1 is now 4096 (= the window) behind the newest, 4097
    assert len(dec.feed(grams[1])) == 1
    assert dec.stats.restarts == 0
    assert dec.stats.reordered == 1 and dec.stats.lost == 0


def test_an_older_partial_preview_does_not_push_newer_ones_out_of_a_full_buffer():
    enc = WireEncoder()
    jpeg = bytes(range(256)) * 12  # 3 fragments
    frags = {f: enc.preview(PreviewMessage(frame=f, t_us=f * 100, jpeg=jpeg)) for f in (5, 10, 11, 12)}
    dec = WireDecoder(max_previews_in_flight=3)
    for f in (10, 11, 12):
        for g in frags[f][:-1]:
            dec.feed(g)
    assert dec.stats.previews_incomplete == 0
    # a straggler of an older frame arrives while the buffer is full: ignored, nothing evicted
    assert dec.feed(frags[5][0]) == []
    assert dec.stats.previews_incomplete == 0
    assert sorted(dec._partial) == [10, 11, 12]
    # and frame 10 still completes
    out = dec.feed(frags[10][-1])
    assert [m.frame for m in out] == [10] and out[0].jpeg == jpeg


def test_after_a_sender_restart_the_new_runs_previews_are_shown():
    # the onboard restarted: its frame numbers start again below the last preview shown
    dec = WireDecoder()
    old = WireEncoder(first_seq=10)
    for g in old.preview(PreviewMessage(frame=900, t_us=900, jpeg=b"old")):
        dec.feed(g)
    for i in range(3):
        dec.feed(old.status(_status(i)))
    new = WireEncoder(first_seq=0x9E3779B9)  # a random first number: the decoder sees a restart
    dec.feed(new.status(_status(0)))
    assert dec.stats.restarts == 1
    out = [m for g in new.preview(PreviewMessage(frame=3, t_us=3, jpeg=b"new")) for m in dec.feed(g)]
    assert [(m.frame, m.jpeg) for m in out] == [(3, b"new")]


def test_a_result_that_fits_exactly_keeps_all_the_objects_that_fit():
    # pad the status so that the payload with k objects is exactly the room of one datagram
    room = MAX_DATAGRAM_BYTES - _OVERHEAD
    objects = tuple((float(i), 2.0, 3.0, 4.0) for i in range(60))

    def msg(status: str) -> ResultMessage:
        return ResultMessage(frame=1, t_us=1, prev_from_cur=None, track=None, score=None, window=None,
                             objects=objects, ms=1.0, status=status)

    k = 20
    base = len(_json(_result_dict(msg(""), objects[:k], len(objects) - k)))
    assert base < room
    m = msg("x" * (room - base))
    assert len(_json(_result_dict(m, objects[:k], len(objects) - k))) == room
    dec = WireDecoder()
    (got,) = dec.feed(encode_result(m, 0))
    assert len(got.objects) == k and got.objects_dropped == len(objects) - k
    assert got.status == m.status  # nothing truncated: it fitted


def test_a_very_long_log_state_still_fits_one_datagram():
    # the log's "stopped: <why>" can be an OS error naming a long path: uncapped, the STATUS went
    # over 1200 bytes, the receiver dropped every one as bad, and the log alarm never showed
    why = "stopped: " + "/very/long/path" * 300
    gram = WireEncoder().status(StatusMessage(t_us=1, fps=15.0, budget_misses=0, dropped_frames=0,
                                              log_state=why, log_alarm=True, log_dropped=3))
    assert len(gram) <= MAX_DATAGRAM_BYTES
    (msg,) = WireDecoder().feed(gram)
    assert msg.log_alarm and msg.log_state == why[:200]
