"""The review's frame counters: a frame the plant sent again (its resend of a frame in flight) is the lockstep
protocol at work and is counted; a frame never sent is a break."""

from __future__ import annotations

import json

from ground.review import LogReview


def _sensor(frame: int, robot: int = 0) -> bytes:
    return json.dumps({"sensors": {"robot": robot, "frame": frame, "time_s": frame * 0.02}, "peers": []},
                      separators=(",", ":")).encode()


def _review(frames: list[int]) -> LogReview:
    review = LogReview(keep_series=False)
    for frame in frames:
        review._sensor(0, 0, _sensor(frame))
    return review


def test_frames_in_flight_sent_again_are_counted_not_a_break() -> None:
    review = _review([0, 1, 2, 3, 2, 3, 4, 5])  # two frames in flight (a command delay of 1), both sent again
    assert review.invariants["frame_counters"].held
    assert review.robots[0].resent_frames == 2


def test_a_frame_never_sent_still_breaks_the_counter() -> None:
    review = _review([0, 1, 2, 4, 5])
    assert not review.invariants["frame_counters"].held
    assert review.robots[0].resent_frames == 0
