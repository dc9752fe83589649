"""The science API and the in-process fault paths no other test drove: bad arguments refused in one ValueError naming
them, faults that strike together or strike every grip, and invariants of the model (closed-form where there is one)."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from craterhaul.app.mission import run_mission
from craterhaul.profile import load_profile, profile_from_dict, profile_to_dict
from sim_hil.faults import PlantFaults
from sim_hil.lockstep import idle_command
from sim_hil.plant import Plant

ROOT = Path(__file__).resolve().parents[1]
CLIMB = profile_to_dict(load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml"))


def climb(faults: list[dict], time_limit_s: float = 20.0, seed: int = 1):
    data = copy.deepcopy(CLIMB)
    data["mission"]["time_limit_s"], data["mission"]["seed"] = time_limit_s, seed
    data["faults"] = faults
    return profile_from_dict(data)


class Capacities:
    """`each_frame` hook: every robot's grip capacity, frame by frame."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def __call__(self, plant, robots) -> None:
        self.rows.append(plant.dynamics.capacity[0].tolist())

    def of(self, robot: int) -> list[float]:
        return [row[robot] for row in self.rows]


# ------------------------------------------------------------------------------------------------
# Grip faults


def test_a_certain_grip_fail_empties_every_grip_caught_so_the_robot_gives_up_safe() -> None:
    """grip_fail with probability 1 on robot 0 from the start: its first hop's grip and every retry hold nothing, so
    after hop.max_attempts it is SAFE. (The profile's capacity is one constant: judged by a capacity that changed,
    a new grip drew the number the last one had and was never struck: the run climbed on to its time limit.)"""
    profile = climb([{"kind": "grip_fail", "target": 0, "start_s": 0.0, "magnitude": 1.0}])
    watch = Capacities()
    summary = run_mission(profile, each_frame=watch).summary
    assert watch.of(0)[0] == profile.grip.capacity_n  # the grip held at the start is not one caught meanwhile
    assert 0.0 in watch.of(0)
    assert summary["end"] == "a robot is SAFE" and not summary["success"]
    assert summary["failed_grips"] == profile.hop.max_attempts and summary["hops"] == 0


@pytest.mark.parametrize(("faults", "left"), [
    # Two drops on one robot at once compound: 40 N -> 20 -> 10.
    ([("grip_capacity_drop", 0.5), ("grip_capacity_drop", 0.5)], 0.25),
    # A fail that never draws true, listed first, leaves the drop after it to act.
    ([("grip_fail", 0.0), ("grip_capacity_drop", 0.5)], 0.5),
])
def test_two_grip_faults_on_one_robot_at_once_both_act(faults, left) -> None:
    profile = climb([{"kind": kind, "target": 2, "start_s": 3.0, "duration_s": 0.5, "magnitude": magnitude}
                     for kind, magnitude in faults], time_limit_s=4.0)
    watch = Capacities()
    run_mission(profile, each_frame=watch)
    assert min(watch.of(2)) == pytest.approx(left * profile.grip.capacity_n)


def test_a_grip_cut_below_its_load_slips_and_the_faults_count_the_slip() -> None:
    """Robot 2 gripped at rest, its spines cut to 1% (0.4 N, under the load they bear): one slip, the faults'."""
    profile = climb([{"kind": "grip_capacity_drop", "target": 2, "start_s": 0.1, "duration_s": 0.2,
                      "magnitude": 0.99}])
    plant, faults = Plant(profile), PlantFaults(profile)
    for frame in range(25):
        faults.step(plant, [idle_command(robot, frame) for robot in range(plant.robots)])
    assert plant.slips == [0, 0, 1] and faults.slips_caused == 1
    assert plant.truth().hold == [True, True, False]
