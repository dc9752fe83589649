"""The fault model (issue 16): each kind changes what it should, at its sim time, and nothing else; the team
withstands slips, kills and hangs (never two released at once, fall-back at most 0.5 m, a loss detected within
1 s of sim time); runs with faults are reproducible."""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from craterhaul.app.campaign import payload_fall_back
from craterhaul.app.commands.simulate import fault_note
from craterhaul.app.mission import run_mission
from craterhaul.faults import FaultKind, active, answering, end_s, is_active, on_link
from craterhaul.messages import ActuatorCommand, RobotStatus, SensorFrame
from craterhaul.modes import AIRBORNE, GripState, Mode
from craterhaul.profile import Fault, ProfileError, dump_toml, load_profile, profile_from_dict, profile_to_dict
from fsw.belief import RobotBelief, beliefs_for_faults
from sim_hil.faults import PlantFaults, StatusForwarding
from sim_hil.plant import Plant

ROOT = Path(__file__).resolve().parents[1]
BASE = profile_to_dict(load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml"))
# The paper's climb from the start: robot 0 hops at 1.2 s, 1 at 4.3 s, 2 at 7.5 s, then 0 again at 10.6 s.
MID_CLIMB_S = 12.0   # robot 0 landing from its second hop, 1 and 2 gripped


def faulted(faults: list[dict], time_limit_s: float = 25.0, seed: int = 1):
    data = copy.deepcopy(BASE)
    data["mission"]["time_limit_s"], data["mission"]["seed"] = time_limit_s, seed
    data["faults"] = faults
    return profile_from_dict(data)


class Watch:
    """`each_frame` hook: the plant's truth of every frame (hold, payload), and every robot's mode."""

    def __init__(self) -> None:
        self.times, self.holds, self.payload, self.modes, self.thrusts, self.capacities = [], [], [], [], [], []

    def __call__(self, plant, robots) -> None:
        truth = plant.truth()
        self.times.append(truth.time_s)
        self.holds.append(truth.hold)
        self.payload.append(truth.payload_position)
        self.modes.append([r.mode for r in robots])
        self.thrusts.append(plant.dynamics.thrust[0].copy())
        self.capacities.append(truth.capacities_n)

    def most_released(self) -> int:
        return max(sum(1 for held in hold if not held) for hold in self.holds)

    def fall_back(self, profile, since_s: float) -> float:
        return payload_fall_back(np.array(self.payload), np.array(self.times), profile, since_s)


def frame(robot: int = 0, time_s: float = 1.0, ranges=(5.0, 6.0, 7.0, 8.0), load: float = 3.0) -> SensorFrame:
    return SensorFrame(robot=robot, frame=50, time_s=time_s, imu_specific_force=[0.1, 0.2, 1.6], spine_load_n=load,
                       tether_tension_n=2.0, tether_direction=[0.0, -1.0, 0.0], contact=True,
                       beacon_ranges=list(ranges) if ranges is not None else None)


def status(robot: int, time_s: float) -> RobotStatus:
    return RobotStatus(robot=robot, time_s=time_s, mode=Mode.GRIPPED, grip_state=GripState.ENGAGED, hops_done=0,
                       position=[0.0, 0.0, 0.0], position_sigma=[0.0, 0.0, 0.0])


# ------------------------------------------------------------------------------------------------
# The schedule and the profile


def test_a_fault_acts_from_its_start_to_its_end_and_a_kill_for_good() -> None:
    weak = Fault(kind="thruster_weak", target=1, start_s=2.0, duration_s=3.0, magnitude=0.5)
    assert [is_active(weak, t) for t in (1.99, 2.0, 4.99, 5.0)] == [False, True, True, False]
    assert end_s(Fault(kind="robot_killed", target=0, start_s=1.0, duration_s=2.0)) == math.inf
    assert end_s(Fault(kind="beacon_dropout", target=0, start_s=1.0)) == math.inf  # duration 0: to the end
    assert is_active(Fault(kind="model_mismatch", target=0, start_s=50.0), 0.0)  # a belief holds from the start
    hung = Fault(kind="robot_hung", target=2, start_s=10.0, duration_s=3.0)
    assert [answering([hung], 2, t) for t in (9.9, 10.0, 12.9, 13.0)] == [True, False, False, True]
    assert answering([hung], 1, 11.0)
    assert active([weak, hung], 11.0) == [hung] and active([weak, hung], 3.0, target=1) == [weak]
    link = Fault(kind="link_partitioned", target=0, peer=2)
    assert on_link(link, 2, 0) and on_link(link, 0, 2) and not on_link(link, 0, 1)
    everyone = Fault(kind="link_partitioned", target=0)
    assert on_link(everyone, 1, 0) and on_link(everyone, 0, 2) and not on_link(everyone, 1, 2)


def test_faults_load_from_toml_and_write_back(tmp_path) -> None:
    text = (ROOT / "mission_profiles" / "climb_up_15deg.toml").read_text()
    path = tmp_path / "p.toml"
    path.write_text('[[faults]]\nkind = "robot_hung"\ntarget = 1\nstart_s = 60.0\nduration_s = 3.0\n\n'
                    '[[faults]]\nkind = "beacon_bias"\ntarget = 2\nstart_s = 5.0\nmagnitude = 0.2\n\n' + text)
    profile = load_profile(path)
    assert [(f.kind, f.target, f.start_s) for f in profile.faults] == [("robot_hung", 1, 60.0), ("beacon_bias", 2, 5.0)]
    again = profile_from_dict(tomllib.loads(dump_toml(profile_to_dict(profile))))
    assert again.faults == profile.faults
    assert fault_note(profile).startswith("faults: 2 applied at their sim time in one process")
    assert fault_note(faulted([])) is None


@pytest.mark.parametrize("entry, message", [
    ({"kind": "thruster_melted"}, "faults[0].kind = 'thruster_melted': must be one of"),
    ({"kind": "robot_killed", "target": 3}, "faults[0].target = 3: must be below robots.count = 3"),
    ({"kind": "link_delayed", "target": 1, "peer": 1}, "faults[0].peer = 1: a link's other end"),
    ({"kind": "thruster_weak", "magnitude": 1.5}, "faults[0].magnitude = 1.5: must be <= 1 for thruster_weak"),
    ({"kind": "robot_hung", "target": 0}, "faults[0].duration_s = 0.0: a robot_hung fault must last > 0 s"),
    ({"kind": "imu_bias", "start_s": -1.0}, "faults[0].start_s = -1.0: must be >= 0"),
    ({"kind": "imu_bias", "when": 3}, "faults[0].when: unknown key"),
    ({"kind": "model_mismatch", "quantity": "gravity"}, "faults[0].quantity = 'gravity': must be one of"),
])
def test_a_bad_fault_is_refused_in_one_line(entry, message) -> None:
    with pytest.raises(ProfileError) as error:
        faulted([entry])
    assert str(error.value).startswith(message) and "\n" not in str(error.value)


def test_the_old_whole_run_faults_table_is_refused_in_one_line() -> None:
    data = copy.deepcopy(BASE)
    data["faults"] = {"thrust_efficiency": 0.5}
    with pytest.raises(ProfileError, match=r"^\[faults\]: a table; faults are now \[\[faults\]\] entries"):
        profile_from_dict(data)


# ------------------------------------------------------------------------------------------------
# Each kind changes what it should, and nothing else


def test_a_weak_thruster_halves_the_thrust_the_plant_applies_from_its_start() -> None:
    profile = faulted([{"kind": "thruster_weak", "target": 1, "start_s": 0.1, "magnitude": 0.5},
                       {"kind": "thruster_stuck_off", "target": 2, "start_s": 0.06, "duration_s": 0.04}])
    plant, faults = Plant(profile), PlantFaults(profile)
    plant.sense_initial()
    applied = []
    for k in range(8):
        commands = [ActuatorCommand(robot=i, frame=k, thrust=[0.0, 1.0, 2.0]) for i in range(3)]
        faults.step(plant, commands)
        applied.append(plant.dynamics.thrust[0].tolist())
    times = [round(k * plant.frame_period, 2) for k in range(8)]  # each frame's commands act from its start
    for k, t in enumerate(times):
        assert applied[k][0] == [0.0, 1.0, 2.0]
        assert applied[k][1] == ([0.0, 0.5, 1.0] if t >= 0.1 else [0.0, 1.0, 2.0]), t
        assert applied[k][2] == ([0.0, 0.0, 0.0] if 0.06 <= t < 0.1 else [0.0, 1.0, 2.0]), t


def test_sensor_faults_change_only_their_reading_of_their_robot_in_their_window() -> None:
    profile = faulted([{"kind": "beacon_bias", "target": 0, "start_s": 1.0, "duration_s": 1.0, "magnitude": 0.3},
                       {"kind": "beacon_dropout", "target": 1, "start_s": 1.0, "duration_s": 1.0},
                       {"kind": "imu_bias", "target": 2, "start_s": 1.0, "magnitude": 0.05},
                       {"kind": "load_cell_stuck", "target": 0, "start_s": 1.5}])
    faults = PlantFaults(profile)
    before = [frame(i, 0.98) for i in range(3)]
    assert faults.frames(before, 0.98) == before
    during = faults.frames([frame(i, 1.0) for i in range(3)], 1.0)
    assert during[0].beacon_ranges == pytest.approx([5.3, 6.3, 7.3, 8.3]) and during[0].spine_load_n == 3.0
    assert during[1].beacon_ranges is None and during[1] == dataclasses.replace(frame(1, 1.0), beacon_ranges=None)
    assert during[2].imu_specific_force == pytest.approx([0.15, 0.2, 1.6])
    assert during[2].beacon_ranges == frame(2).beacon_ranges
    assert faults.frames([frame(0, 1.2, ranges=None)], 1.2)[0].beacon_ranges is None  # no epoch, nothing biased
    stuck = [faults.frames([frame(0, t, load=load)], t)[0].spine_load_n for t, load in ((1.5, 4.0), (1.6, 9.0))]
    assert stuck == [4.0, 4.0]
    after = faults.frames([frame(i, 2.0) for i in range(3)], 2.0)
    assert after[0].beacon_ranges == frame(0).beacon_ranges and after[1].beacon_ranges == frame(1).beacon_ranges


def test_a_beacon_bias_moves_the_estimate_not_the_truth() -> None:
    """Robot 2 stays gripped until 7.5 s: its biased ranges move its estimate, and no body of the plant."""
    bias = {"kind": "beacon_bias", "target": 2, "start_s": 1.0, "magnitude": 0.5}
    runs = {}
    for name, faults in (("clean", []), ("biased", [bias])):
        watch, estimates = Watch(), []

        def hook(plant, robots, watch=watch, estimates=estimates) -> None:
            watch(plant, robots)
            estimates.append(robots[2].navigation.estimator.ekf.x[:3].copy())
        run_mission(faulted(faults, time_limit_s=5.0), each_frame=hook)
        runs[name] = (watch, np.array(estimates))
    (clean, clean_estimate), (biased, biased_estimate) = runs["clean"], runs["biased"]
    assert clean.payload == biased.payload and clean.holds == biased.holds
    moved = np.linalg.norm(biased_estimate[-1] - clean_estimate[-1])
    assert moved > 0.05, moved
    assert np.array_equal(biased_estimate[:49], clean_estimate[:49])  # frames before 1.0 s


def test_statuses_on_a_faulted_link_are_cut_late_or_dropped() -> None:
    profile = faulted([{"kind": "link_partitioned", "target": 0, "peer": 2, "start_s": 0.1, "duration_s": 0.1},
                       {"kind": "link_delayed", "target": 1, "peer": 2, "start_s": 0.1, "magnitude": 0.04}])
    forwarding = StatusForwarding(profile)
    views = {}
    for k in range(12):
        t = round(k * 0.02, 2)
        views[t] = forwarding.deliver(t, {i: status(i, t) for i in range(3)}, range(3))
    assert views[0.08][2][0].time_s == 0.08 and views[0.08][2][1].time_s == 0.08
    assert 0 not in views[0.1][2] and 2 not in views[0.1][0] and views[0.1][1][0].time_s == 0.1
    assert views[0.2][2][0].time_s == 0.2  # the partition is over
    assert views[0.12][2][1].time_s == pytest.approx(0.08) and views[0.12][1][2].time_s == pytest.approx(0.08)
    assert views[0.12][0][1].time_s == 0.12  # robot 0's link to 1 is not late
    dropping = StatusForwarding(faulted([{"kind": "link_dropped", "target": 1, "magnitude": 0.5}]))
    got = [1 in dropping.deliver(k * 0.02, {i: status(i, k * 0.02) for i in range(3)}, range(3))[0]
           for k in range(400)]
    assert 150 < got.count(False) < 250 and dropping.dropped > got.count(False)  # both directions drop


def test_a_model_mismatch_is_a_wrong_belief_of_its_robot_only() -> None:
    profile = faulted([{"kind": "model_mismatch", "target": 1, "quantity": "payload_mass", "magnitude": 0.2},
                       {"kind": "model_mismatch", "target": 2, "quantity": "beacons", "magnitude": 0.3},
                       {"kind": "model_mismatch", "target": 0, "quantity": "start_position", "magnitude": 0.1}])
    beliefs = beliefs_for_faults(profile)
    truth = [RobotBelief.from_profile(profile, i) for i in range(3)]
    assert beliefs[1].constants.payload_mass == pytest.approx(1.2 * truth[1].constants.payload_mass)
    assert dataclasses.replace(beliefs[1], constants=truth[1].constants) == truth[1]
    assert beliefs[2].beacons[0][0] == pytest.approx(truth[2].beacons[0][0] + 0.3)
    assert beliefs[0].start_position[0] == pytest.approx(truth[0].start_position[0] + 0.1)
    assert beliefs_for_faults(faulted([{"kind": "imu_bias", "magnitude": 0.1}])) is None


# ------------------------------------------------------------------------------------------------
# The team under faults


def test_same_seed_same_faults_same_run() -> None:
    faults = [{"kind": "link_dropped", "target": 1, "start_s": 2.0, "duration_s": 4.0, "magnitude": 0.3},
              {"kind": "grip_fail", "target": 1, "start_s": 3.0, "duration_s": 5.0, "magnitude": 0.5},
              {"kind": "beacon_bias", "target": 0, "start_s": 1.0, "magnitude": 0.1}]
    first, second = (run_mission(faulted(faults, time_limit_s=15.0, seed=3)) for _ in range(2))
    assert np.array_equal(first.payload_positions, second.payload_positions)
    assert np.array_equal(first.robot_positions, second.robot_positions)
    assert first.summary["status_drops"] == second.summary["status_drops"] > 0
    assert first.events == second.events


def test_a_grip_capacity_drop_slips_a_gripped_robot_and_the_team_holds_the_payload() -> None:
    """Robot 2, gripped from the start, keeps 1% of its grip from 3.0 s to 3.5 s: its spines slip and it grips
    again; never two robots released at once in the plant's truth, frame by frame, and the payload falls back
    less than 0.5 m. (A slip while a peer is in flight does put two off their grips: docs/faults.md.)"""
    profile = faulted([{"kind": "grip_capacity_drop", "target": 2, "start_s": 3.0, "duration_s": 0.5,
                        "magnitude": 0.99}], time_limit_s=12.0)
    watch = Watch()
    result = run_mission(profile, each_frame=watch)
    slipped = [t for t, hold, modes in zip(watch.times, watch.holds, watch.modes, strict=True)
               if not hold[2] and modes[2] not in AIRBORNE]
    assert slipped and 3.0 <= slipped[0] < 3.1, slipped[:3]
    assert min(c[2] for c in watch.capacities) == pytest.approx(0.01 * profile.grip.capacity_n)
    regripped = [t for t, hold in zip(watch.times, watch.holds, strict=True) if t > slipped[-1] and hold[2]]
    assert regripped and watch.capacities[-1][2] == profile.grip.capacity_n  # a grip caught after the fault
    assert watch.most_released() <= 1 and result.summary["max_released_at_once"] <= 1
    assert watch.fall_back(profile, 3.0) <= 0.5
    assert result.summary["hops"] >= 3  # the climb went on


def test_a_robot_killed_mid_climb_the_survivors_hold_and_the_loss_is_detected_within_a_second() -> None:
    profile = faulted([{"kind": "robot_killed", "target": 1, "start_s": MID_CLIMB_S}], time_limit_s=60.0)
    watch = Watch()
    result = run_mission(profile, each_frame=watch)
    summary = result.summary
    assert summary["end"] == "robot lost" and summary["robots_lost"] == [1] and not summary["success"]
    assert 0 < summary["detection_latency_s"] <= 1.0 and summary["hold_latency_s"] <= 1.0
    detected = summary["outages"][0]["held_s"]
    after = [(hold, modes, thrust) for t, hold, modes, thrust in
             zip(watch.times, watch.holds, watch.modes, watch.thrusts, strict=True) if t > detected]
    assert all(modes[0] == Mode.HOLD and modes[2] == Mode.HOLD for _, modes, _ in after)
    assert all(hold == [True, True, True] for hold, _, _ in after)  # robot 1 was gripped: its spines stay
    killed_at = watch.times.index(MID_CLIMB_S + 0.02)
    assert all(not thrust[1].any() for thrust in watch.thrusts[killed_at:])
    assert watch.most_released() <= 1
    assert watch.fall_back(profile, MID_CLIMB_S) <= 0.5
    # Lost after sil.robot_lost_after_s of sim time, the mission ends sil.loss_watch_s later.
    assert summary["sim_time_s"] == pytest.approx(MID_CLIMB_S + profile.sil.robot_lost_after_s
                                                  + profile.sil.loss_watch_s, abs=0.05)


def test_a_robot_killed_in_flight_falls_alone_and_the_payload_stays() -> None:
    profile = faulted([{"kind": "robot_killed", "target": 0, "start_s": 11.5}], time_limit_s=40.0)
    watch = Watch()
    result = run_mission(profile, each_frame=watch)
    assert result.summary["detection_latency_s"] <= 1.0 and result.summary["end"] == "robot lost"
    assert result.summary["hold_latency_s"] == pytest.approx(result.summary["detection_latency_s"])  # all gripped
    assert watch.most_released() <= 1
    assert watch.fall_back(profile, 11.5) <= 0.5


def test_a_robot_hung_three_seconds_mid_climb_the_team_holds_resumes_and_succeeds() -> None:
    profile = faulted([{"kind": "robot_hung", "target": 1, "start_s": MID_CLIMB_S, "duration_s": 3.0}],
                      time_limit_s=BASE["mission"]["time_limit_s"])
    watch = Watch()
    result = run_mission(profile, each_frame=watch)
    summary = result.summary
    assert summary["success"], summary
    assert summary["robots_lost"] == [] and summary["detection_latency_s"] <= 1.0
    held = [modes for t, modes in zip(watch.times, watch.modes, strict=True)
            if summary["outages"][0]["held_s"] < t < MID_CLIMB_S + 3.0]
    assert held and all(modes[0] == Mode.HOLD and modes[2] == Mode.HOLD for modes in held)
    assert any("answering again" in text for _, robot, _, text in result.events if robot == 1)
    assert watch.most_released() <= 1 and watch.fall_back(profile, MID_CLIMB_S) <= 0.5


def test_a_team_believing_the_payload_20_percent_heavier_still_climbs() -> None:
    heavier = [{"kind": "model_mismatch", "target": i, "quantity": "payload_mass", "magnitude": 0.2}
               for i in range(3)]
    clean, mismatched = run_mission(faulted([], 30.0)), run_mission(faulted(heavier, 30.0))
    start_y = BASE["payload"]["start"][1]
    climbed = mismatched.summary["payload_final"][1] - start_y
    assert climbed > 0.5 * (clean.summary["payload_final"][1] - start_y) > 0
    assert mismatched.summary["max_released_at_once"] <= 1
    assert mismatched.summary["payload_final"] != clean.summary["payload_final"]  # the belief did act


def test_every_kind_has_its_layer_and_the_campaign_draws_only_known_kinds() -> None:
    from craterhaul.faults import KINDS
    from craterhaul.profile import CampaignSection

    assert set(KINDS) == set(FaultKind)
    assert {info.layer for info in KINDS.values()} == {"plant", "bus", "supervisor", "belief"}
    assert set(CampaignSection().fault_kinds) - {"none"} <= {kind.value for kind in FaultKind}
    docs = (ROOT / "docs" / "faults.md").read_text()
    assert all(f"`{kind.value}`" in docs for kind in FaultKind)
