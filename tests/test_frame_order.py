"""A robot steps the plant's frames each once, in the plant's order, whatever order they come in (`FrameOrder`).

Seen under load: a robot hung about as long as the Zenoh lease lost the first frame after its hang (sent while its
link re-formed), got the next one, and took every resend of the lost one for a repeat it had no answer to; the plant
waited for that answer until the ground gave the run up ("plant silent").
"""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from craterhaul.messages import RobotInput, SensorFrame
from fsw.node import FrameOrder


def _frame(number: int, previous: int) -> RobotInput:
    sensors = SensorFrame(robot=0, frame=number, time_s=number * 0.02, imu_specific_force=[0.0, 0.0, 0.0],
                          spine_load_n=0.0, tether_tension_n=0.0, tether_direction=[0.0, 1.0, 0.0], contact=True)
    return RobotInput(sensors=sensors, peers=[], previous_frame=previous)


def _chain(numbers: list[int]) -> list[RobotInput]:
    """The frames the plant sends one robot, each naming the one before it."""
    return [_frame(number, previous) for previous, number in zip([-1, *numbers], numbers, strict=False)]


def _stepped(order: FrameOrder, arrivals: list[RobotInput]) -> list[int]:
    stepped = []
    for message in arrivals:
        stepped += [due.sensors.frame for due in order.take(message) or []]
    return stepped


def test_a_frame_lost_after_a_hang_is_stepped_when_it_comes_again_before_the_one_that_came_early():
    # Frames 0-249, a hang of ours (250-299 skipped by the plant), then 300 lost and 301 in; the plant resends 300.
    frames = {f.sensors.frame: f for f in _chain([*range(250), 300, 301, 302])}
    order = FrameOrder()
    assert _stepped(order, [frames[n] for n in range(250)]) == list(range(250))
    assert order.take(frames[301]) == []  # came before 300: it waits
    assert [m.sensors.frame for m in order.take(frames[300])] == [300, 301]  # the resend: both, in order
    assert order.take(frames[301]) is None and order.take(frames[300]) is None  # resends of answered frames
    assert _stepped(order, [frames[302]]) == [302]
    assert (order.last_frame, order.gaps, order.repeated) == (302, 50, 2)


def test_the_first_frame_waits_too_when_the_second_comes_first():
    # With a command delay the plant sends frames 0 and 1 before any answer: 1 may come first.
    first, second = _chain([0, 1])
    order = FrameOrder()
    assert order.take(second) == []
    assert [m.sensors.frame for m in order.take(first)] == [0, 1]
    assert (order.gaps, order.repeated) == (0, 0)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_any_arrival_order_with_losses_and_resends_steps_the_plants_frames_once_each_in_order(data):
    skips = data.draw(st.lists(st.integers(1, 4), min_size=2, max_size=25))
    numbers = [sum(skips[: i + 1]) for i in range(len(skips))]  # increasing, with gaps (hangs) between some
    chain = _chain(numbers)
    # Each frame comes once or more (resends), up to two frames in flight (a command delay of one frame): a frame
    # may come after the next one, never after the one after that (the plant waits for its answer first).
    arrivals: list[RobotInput] = []
    for index, frame in enumerate(chain):
        copies = data.draw(st.integers(1, 3))
        late = index > 0 and data.draw(st.booleans())
        if late:  # this one overtakes the previous frame's resend
            arrivals.insert(len(arrivals) - 1, frame)
            copies -= 1
        arrivals += [frame] * copies
    order = FrameOrder()
    stepped = _stepped(order, arrivals)
    assert stepped == numbers
    assert order.gaps == numbers[-1] + 1 - len(numbers)
