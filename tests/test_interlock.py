"""The team's release rule (docs/interlock.md): a robot leaves its grip only while every other live robot is
ENGAGED and on its spines by mode, judged on the current frame's peers; operator hops that would break it
are denied, or wait for their robot's release slot; two robots never off their grips at once (plant truth)."""

from __future__ import annotations

import numpy as np
import pytest

from craterhaul.app.mission import make_flight_software, run_mission
from craterhaul.messages import ActuatorCommand, RobotStatus
from craterhaul.modes import AIRBORNE, GripState, Mode
from craterhaul.profile import profile_from_dict
from fsw.belief import RobotBelief
from fsw.commander import Commander
from fsw.flight_software import RobotFlightSoftware
from fsw.grip_sensing import ENGAGED
from sim_hil.plant import Plant

ENGAGED_GRIPPED = (Mode.GRIPPED, GripState.ENGAGED)


def _profile(delay: int = 0, settle_s: float = 0.0, time_limit_s: float = 20.0):
    # settle_s = 0 (HOP_SETTLE_S may be set so over MAVLink): nothing but the interlock keeps hops apart.
    return profile_from_dict({"mission": {"time_limit_s": time_limit_s}, "hop": {"settle_s": settle_s},
                              "simulation": {"command_delay_frames": delay}})


def _step_alone(robot: RobotFlightSoftware, plant: Plant, frames, peer_state, frames_to_run: int) -> list[str]:
    """Step robot 0 alone on the plant with peers 1 and 2 reporting `peer_state(frame)`: its grip actions."""
    actions = []
    for _ in range(frames_to_run):
        command, _ = robot.step(frames[0], {i: peer_state(frames[0], i) for i in (1, 2)})
        actions.append(command.grip)
        frames = plant.step([command] + [ActuatorCommand(robot=i, frame=0, thrust=[0, 0, 0]) for i in (1, 2)])
    return actions


@pytest.mark.parametrize("what", ["releasing, grip still engaged", "thrusting", "status too old"])
def test_a_release_waits_while_a_peer_is_off_its_grip_by_mode_or_not_heard_from_lately(what):
    profile = _profile(settle_s=0.2)
    plant = Plant(profile)
    robot = make_flight_software(profile)[0]
    period = plant.frame_period

    def status(frame, i, mode=Mode.GRIPPED, age_frames=1):
        return RobotStatus(i, frame.time_s - age_frames * period, mode, ENGAGED, 0, [0, 0, 0], [0, 0, 0])

    bad = {"releasing, grip still engaged": lambda f, i: status(f, i, Mode.RELEASING if i == 2 else Mode.GRIPPED),
           "thrusting": lambda f, i: status(f, i, Mode.THRUSTING if i == 1 else Mode.GRIPPED),
           "status too old": lambda f, i: status(f, i, age_frames=3 if i == 1 else 1)}[what]
    frames = plant.sense_initial()
    actions = _step_alone(robot, plant, frames, bad, 100)  # 2 s: ten times the settle time
    assert "release" not in actions and robot.mode is Mode.GRIPPED
    reason = robot.interlock_reason()
    assert reason == {"releasing, grip still engaged": "robot 2 is RELEASING", "thrusting": "robot 1 is THRUSTING",
                      "status too old": "robot 1's status is 3 frames old (more than 1)"}[what]
    frames = plant.step([ActuatorCommand(robot=i, frame=0, thrust=[0, 0, 0]) for i in range(3)])
    assert "release" in _step_alone(robot, plant, frames, status, 50)  # its turn, the others gripped and fresh


@pytest.mark.parametrize("robots", [1, 2, 3, 5])
@pytest.mark.parametrize("delay", [0, 1, 4])
def test_two_robots_release_slots_are_at_least_the_status_latency_apart(robots, delay):
    """The slot rule k mod (N (L + 1)) = i (L + 1): every robot has one slot a period, and two different
    robots' slots are never closer than L + 1 frames, so the later release sees the earlier one."""
    commanders = [Commander.__new__(Commander) for _ in range(robots)]
    for index, commander in enumerate(commanders):
        commander.robot, commander.status_latency_frames = index, delay
        commander.gait = type("Team", (), {"robots": robots})()
    slots = [[k for k in range(6 * robots * (delay + 1)) if c.release_slot(k)] for c in commanders]
    assert all(len(mine) == 6 for mine in slots)
    gaps = [abs(x - y) for a in range(robots) for b in range(a + 1, robots) for x in slots[a] for y in slots[b]]
    assert not gaps or min(gaps) == delay + 1  # never closer, and no wider than needed


class _Watch:
    """The frame hook: plant truth frame by frame, and the operator's requests when their moment comes."""

    def __init__(self, when, act):
        self.when, self.act = when, act
        self.released_at_once: list[int] = []  # per frame: robots with truth.hold false
        self.answers: dict[int, str] | None = None
        self.frame_of_requests: int | None = None

    def __call__(self, plant: Plant, robots: list[RobotFlightSoftware]) -> None:
        self.released_at_once.append(plant.truth().hold.count(False))
        if self.answers is None and self.when(plant, robots):
            self.frame_of_requests = plant.frame
            self.answers = self.act(robots)


def _hop_up(robots: list[RobotFlightSoftware], which=(1, 2)) -> dict[int, str]:
    """HOP_TO 0.1 m up-slope of where each robot believes it is (through `request_hop`, as the link does)."""
    answers = {}
    for i in which:
        x, y, _ = robots[i].estimator.position
        answers[i] = robots[i].request_hop(float(x), float(y) + 0.1)
    return answers


def _old_interlock(monkeypatch) -> None:
    """The interlock as it was: peers' grip states only, no mode, no age, no slot, an operator hop at once."""
    def grip_only(self, now, peers, alive):
        return next((f"robot {i} is {s.grip_state}" for i, s in peers.items()
                     if i != self.robot and s.grip_state != ENGAGED), "")

    monkeypatch.setattr(Commander, "team_interlock", grip_only)
    monkeypatch.setattr(Commander, "peer_off_grip", lambda self, peers, alive: grip_only(self, 0.0, peers, alive))
    monkeypatch.setattr(Commander, "release_slot", lambda self, frame: True)
    monkeypatch.setattr(Commander, "_turn_holder_held", lambda self, hops, peers, alive: True)
    monkeypatch.setattr(Commander, "_settle_needed_s", lambda self: self.settle_s)


def _sees_robot_0_releasing(plant: Plant, robots: list[RobotFlightSoftware]) -> bool:
    seen = [robots[i].commander.peers.get(0) for i in (1, 2)]
    return all(s is not None and s.mode is Mode.RELEASING and s.grip_state is GripState.ENGAGED for s in seen)


@pytest.mark.parametrize("delay", [0, 1])
def test_hop_to_while_a_robot_is_releasing_is_denied_and_never_two_robots_leave_their_grips(delay):
    watch = _Watch(_sees_robot_0_releasing, _hop_up)
    result = run_mission(_profile(delay), each_frame=watch)
    assert watch.answers == {1: "hop denied: robot 0 is RELEASING", 2: "hop denied: robot 0 is RELEASING"}
    assert max(watch.released_at_once) == 1 and result.summary["max_released_at_once"] == 1
    assert result.summary["hops"] >= 4  # the climb went on past the refused hops
    denied = [(robot, severity, text.endswith("denied: robot 0 is RELEASING")) for _, robot, severity, text
              in result.events if "denied" in text]
    assert denied == [(1, "WARNING", True), (2, "WARNING", True)]  # each robot says so in its events


def _robot_0_releasing_unseen(plant: Plant, robots: list[RobotFlightSoftware]) -> bool:
    seen = [robots[i].commander.peers.get(0) for i in (1, 2)]
    return robots[0].mode is Mode.RELEASING and all(s is not None and s.mode is Mode.GRIPPED for s in seen)


@pytest.mark.parametrize("delay", [0, 1])
def test_hop_tos_accepted_before_a_release_is_seen_wait_for_it_and_then_one_another(delay):
    """The same requests a frame too early for robots 1 and 2 to see robot 0's release: accepted (queued),
    then flown one at a time once robot 0 has landed (robot 1 on its turn, robot 2 once robot 1 holds)."""
    watch = _Watch(_robot_0_releasing_unseen, _hop_up)
    result = run_mission(_profile(delay, time_limit_s=30.0), each_frame=watch)
    assert watch.answers == {1: "", 2: ""}
    assert max(watch.released_at_once) == 1
    assert sorted(robot for _, robot, _, text in result.events if "operator hop done" in text) == [1, 2]


def test_the_old_interlock_let_the_same_hop_tos_put_the_whole_team_in_the_air(monkeypatch):
    """The finding, reproduced with the interlock as it was (grip states one frame old, no modes): the same
    requests are accepted and all three robots are off their grips together."""
    _old_interlock(monkeypatch)
    watch = _Watch(_sees_robot_0_releasing, _hop_up)
    run_mission(_profile(), each_frame=watch)
    assert watch.answers == {1: "", 2: ""}
    assert max(watch.released_at_once) == 3


def _team_held(plant: Plant, robots: list[RobotFlightSoftware]) -> bool:
    """Hold the whole team once; True when every robot is in HOLD and every peer's status shows it."""
    if plant.frame == 1:
        for robot in robots:
            robot.operator_hold(True)
    return plant.frame > 1 and all(r.mode is Mode.HOLD and all(
        i in r.commander.peers and r.commander.peers[i].mode is Mode.HOLD for i in range(3) if i != r.robot)
        for r in robots)


@pytest.mark.parametrize("delay", [0, 2])
def test_two_operator_hops_at_once_take_turns_in_their_slots(delay):
    """The race: both robots see the other gripped in the same frame. Their release slots keep them apart,
    and both hops are flown, one after the other."""
    watch = _Watch(_team_held, _hop_up)
    result = run_mission(_profile(delay, time_limit_s=25.0), each_frame=watch)
    assert watch.answers == {1: "", 2: ""}
    assert max(watch.released_at_once) == 1
    done = [(time_s, robot) for time_s, robot, _, text in result.events if "operator hop done" in text]
    assert sorted(robot for _, robot in done) == [1, 2]
    releases = [time_s for time_s, robot, _, text in result.events if "operator hop to" in text and "queued" in text]
    assert len(releases) == 2


def test_without_the_slots_the_same_two_hops_leave_together(monkeypatch):
    monkeypatch.setattr(Commander, "release_slot", lambda self, frame: True)
    watch = _Watch(_team_held, _hop_up)
    run_mission(_profile(), each_frame=watch)
    assert watch.answers == {1: "", 2: ""}
    assert max(watch.released_at_once) == 2


def test_run_mission_takes_a_belief_per_robot():
    profile = _profile(settle_s=1.0, time_limit_s=3.0)
    beliefs = [RobotBelief.from_profile(profile, i) for i in range(profile.robots.count)]
    moved = beliefs[2].start_position
    beliefs[2] = RobotBelief.from_profile(profile, 2, start_position=(moved[0] + 0.01, moved[1], moved[2]))
    robots = make_flight_software(profile, beliefs)
    assert [r.belief for r in robots] == beliefs
    np.testing.assert_allclose(robots[2].estimator.position, beliefs[2].start_position)
    with pytest.raises(ValueError, match="beliefs: 2 given for robots.count = 3"):
        make_flight_software(profile, beliefs[:2])
    seen = []
    run_mission(profile, beliefs=beliefs, each_frame=lambda plant, team: seen.append(team[2].belief))
    assert seen and all(b is beliefs[2] for b in seen)


def test_a_robot_on_its_spines_by_mode_is_never_airborne():
    assert not {Mode.GRIPPED, Mode.HOLD, Mode.SAFE, Mode.DONE} & AIRBORNE and ENGAGED_GRIPPED[0] not in AIRBORNE
