"""Team planning: validity of every path state, payload, hops, seeds, failures, and the CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import ground.planner as planner_module
from craterhaul.app.cli import main
from craterhaul.errors import UserError
from craterhaul.terrain import Terrain, tilted_plane
from ground.planner import (
    PAPER_ALGORITHM,
    PayloadModel,
    PlannerSettings,
    PlanningFailed,
    TeamSpace,
    formation,
    payload_offset,
    plan_team,
)

PROFILE = "mission_profiles/crater_wall_traverse.toml"
DEM_PROFILE = "mission_profiles/valley_ridge_dem.toml"
TURN_PROFILE = "mission_profiles/valley_turn.toml"
REACH, ANGLES = 2.0, [60.0, 90.0, 120.0]
PAYLOAD = PayloadModel(radius_m=1.0, offset_m=payload_offset(REACH, ANGLES), thrust_max_n=15.0)  # the climbs' robots


def walled_slope(gap: tuple[float, float] = (7.0, 11.0)) -> Terrain:
    """A 20 deg slope, 12 m x 12 m at 5 cm, with a 1 m high wall across y = 6 broken by a gap."""
    plane = tilted_plane((12.0, 12.0), 0.05, 20.0)
    x, y = np.meshgrid(*plane.node_coordinates())
    wall = (np.abs(y - 6.0) < 0.4) & ~((x > gap[0]) & (x < gap[1]))
    return Terrain(plane.heights + 1.0 * wall, 0.05, source="walled slope")


def rest_formation(terrain: Terrain, payload_xy: tuple[float, float]) -> np.ndarray:
    """The team that rests the payload at payload_xy (the planner's endpoint formation)."""
    return planner_module.PayloadStatics(terrain, PAYLOAD).formation(payload_xy)[0]


START = rest_formation(walled_slope(), (4.0, 1.5))
GOAL = rest_formation(walled_slope(), (4.0, 8.5))  # the straight line crosses the wall


@pytest.fixture(scope="module")
def terrain() -> Terrain:
    return walled_slope()


@pytest.fixture(scope="module", params=["default", PAPER_ALGORITHM])
def planned(request, terrain):
    settings = PlannerSettings(seed=3) if request.param == "default" else \
        PlannerSettings(algorithm=PAPER_ALGORITHM, seed=3, range_m=0.5)
    return settings, plan_team(terrain, START, GOAL, settings, PAYLOAD, (4.0, 1.5))


def test_every_path_state_is_valid_and_meets_the_separation_bounds(terrain, planned) -> None:
    settings, plan = planned
    path = plan.team_path
    assert np.allclose(path[0], START) and np.allclose(path[-1], GOAL)
    # Independently of the planner's checker: robots off (inflated) obstacles, inside the map.
    space = TeamSpace(terrain, 3, settings)
    assert space.robots_free(path).all()
    j, i = terrain.nearest_index(path[..., 0], path[..., 1])
    assert not terrain.obstacle_map[j, i].any()
    consecutive = np.linalg.norm(np.diff(path, axis=1), axis=2)
    assert consecutive.max() <= settings.max_separation_m
    for a in range(3):
        for b in range(a + 1, 3):
            assert np.linalg.norm(path[:, a] - path[:, b], axis=1).min() >= settings.min_spacing_m
    # Dense: no robot moves farther than a robot radius between checked states.
    assert np.linalg.norm(np.diff(path, axis=0), axis=2).max() <= settings.robot_radius_m + 1e-9
    # The straight line was blocked: the team went through the gap.
    crossing = np.argmin(np.abs(path[:, :, 1].mean(axis=1) - 6.0))
    assert 7.0 < path[crossing, :, 0].mean() < 11.0


def test_payload_path_is_collision_free(terrain, planned) -> None:
    _, plan = planned
    space = TeamSpace(terrain, 3, PlannerSettings())
    p = plan.payload_path
    j, i = terrain.nearest_index(p[:, 0], p[:, 1])
    assert terrain.contains(p[:, 0], p[:, 1]).all()
    assert space.clearance_m[j, i].min() >= PAYLOAD.radius_m
    assert np.allclose(p[0], (4.0, 1.5), atol=1e-6)


def test_hops_respect_max_hop_and_move_one_robot_at_a_time(planned) -> None:
    settings, plan = planned
    for r, points in enumerate(plan.landings):
        assert np.allclose(points[0], START[r]) and np.allclose(points[-1], GOAL[r])
        assert np.linalg.norm(np.diff(points, axis=0), axis=1).max() <= settings.max_hop_m + 1e-9
    # Replay the hop order: each landing once, in order, and the team stays together throughout.
    at = [0, 0, 0]
    positions = START.copy()
    for robot, landing in plan.hop_order:
        assert landing == at[robot] + 1
        at[robot] = landing
        positions[robot] = plan.landings[robot][landing]
        consecutive = np.linalg.norm(np.diff(positions, axis=0), axis=1)
        assert consecutive.max() <= settings.max_separation_m + 1e-9
    assert at == [len(points) - 1 for points in plan.landings]


def test_same_seed_same_plan(terrain) -> None:
    settings = PlannerSettings(seed=11)
    a = plan_team(terrain, START, GOAL, settings, PAYLOAD, (4.0, 1.5))
    b = plan_team(terrain, START, GOAL, settings, PAYLOAD, (4.0, 1.5))
    assert np.array_equal(a.team_path, b.team_path)
    assert a.hop_order == b.hop_order


def test_other_planner_by_name(terrain) -> None:
    # RRTConnect's paths hug the wall, where the hops' lift-off needs most thrust: it takes re-plans to clear them.
    plan = plan_team(terrain, START, GOAL, PlannerSettings(algorithm="RRTConnect", payload_retries=10), PAYLOAD,
                     (4.0, 1.5))
    assert plan.planner == "RRTConnect" and len(plan.hop_order) > 0
    with pytest.raises(UserError, match="not an OMPL geometric planner"):
        plan_team(terrain, START, GOAL, PlannerSettings(algorithm="NoSuchPlanner"), PAYLOAD)


@pytest.fixture
def searches(monkeypatch) -> list[int]:
    """Counts the OMPL searches a plan_team call runs: "fails at once" means before any search, which a
    count shows on a busy machine where a stopwatch would not."""
    calls: list[int] = []
    solve = planner_module._solve_ompl

    def counted(*args, **kwargs):
        calls.append(1)
        return solve(*args, **kwargs)

    monkeypatch.setattr(planner_module, "_solve_ompl", counted)
    return calls


def test_cut_off_goal_fails_at_once(searches) -> None:
    closed = walled_slope(gap=(20.0, 20.0))
    with pytest.raises(PlanningFailed, match="unreachable"):
        plan_team(closed, START, GOAL, PlannerSettings(time_limit_s=5.0), PAYLOAD)
    assert searches == []


def test_passage_too_narrow_for_the_payload_fails_at_once(searches) -> None:
    # Single robots fit through the gap (1.6 m less 0.5 m of step hazard on each side), so every
    # robot's map is connected, but the hanging payload's is not.
    narrow = walled_slope(gap=(8.2, 9.8))
    with pytest.raises(PlanningFailed, match="unreachable for the payload") as caught:
        plan_team(narrow, START, GOAL, PlannerSettings(time_limit_s=5.0), PAYLOAD, (4.0, 1.5))
    assert searches == []
    assert "\n" not in str(caught.value)


def test_lazy_payload_check_replans_until_the_payload_is_clear(terrain) -> None:
    # Without the proxy the payload is only checked once a team path exists (the paper's lazy check).
    settings = PlannerSettings(seed=5, payload_proxy=False, payload_retries=8)
    plan = plan_team(terrain, START, GOAL, settings, PAYLOAD, (4.0, 1.5))
    space = TeamSpace(terrain, 3, settings)
    j, i = terrain.nearest_index(plan.payload_path[:, 0], plan.payload_path[:, 1])
    assert space.clearance_m[j, i].min() >= PAYLOAD.radius_m
    assert plan.attempts >= len(plan.blocked_regions) + 1


def test_payload_that_cannot_follow_is_reported_plainly(searches) -> None:
    # Robots fit through the gap one by one; the 2 m payload does not. Lazily, that shows only
    # after a team path exists; the bounded re-plans then give up with one line.
    narrow = walled_slope(gap=(8.2, 9.8))
    settings = PlannerSettings(payload_proxy=False, payload_retries=2, time_limit_s=3.0, max_separation_m=3.0)
    with pytest.raises(PlanningFailed) as caught:
        plan_team(narrow, START, GOAL, settings, PAYLOAD, (4.0, 1.5))
    # Bounded, not a loop: each collision blocks one region, each failed search unblocks one, so at most
    # retries + 1 collisions, as many unblocks, and the first search.
    assert 1 <= len(searches) <= 2 * (settings.payload_retries + 1) + 1
    assert "payload" in str(caught.value) or "no path" in str(caught.value)
    assert "\n" not in str(caught.value)


def test_goal_on_an_obstacle_or_off_the_map_is_a_user_error(terrain) -> None:
    on_wall = formation((4.0, 4.2), REACH, ANGLES)  # robots on the wall at y = 6
    with pytest.raises(UserError, match="goal: robot .* on an obstacle"):
        plan_team(terrain, START, on_wall, PlannerSettings(), PAYLOAD)
    with pytest.raises(UserError, match="goal: robot .* outside the map"):
        plan_team(terrain, START, GOAL + [0.0, 5.0], PlannerSettings(), PAYLOAD)
    spread = GOAL.copy()
    spread[2] = [0.5, 10.0]
    with pytest.raises(UserError, match="max_separation_m"):
        plan_team(terrain, START, spread, PlannerSettings(), PAYLOAD)


def test_cli_writes_plan_json_and_picture(tmp_path, capsys) -> None:
    assert main(["plan", DEM_PROFILE, "--out", str(tmp_path)]) == 0
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert [robot["id"] for robot in plan["robots"]] == [0, 1, 2]
    assert all(len(robot["landings"]) > 2 for robot in plan["robots"])
    assert {tuple(entry) for entry in plan["hop_order"]} == {
        (robot["id"], k) for robot in plan["robots"] for k in range(1, len(robot["landings"]))}
    assert len(plan["payload_path"]) > 2 and plan["max_hop_m"] == 0.5
    assert plan["planning_time_s"] > 0 and plan["planner"]
    assert plan["terrain"]["cell_size_m"] == 0.06 and "valley_ridge.npz" in plan["terrain"]["source"]
    assert plan["payload_max_jump_m"] < plan["max_hop_m"] and plan["landing_hold_n"] <= plan["thrust_limit_n"]
    assert (tmp_path / "plan.png").stat().st_size > 10_000
    # The payload path's distance from the profile's payload start and goal is reported, not hidden.
    start, goal = np.array(plan["payload_path"][0]), np.array(plan["payload_path"][-1])
    from craterhaul.profile import load_profile

    profile = load_profile(DEM_PROFILE)
    assert plan["payload_start_miss_m"] == pytest.approx(np.linalg.norm(start - profile.payload.start[:2]), abs=1e-3)
    assert plan["payload_goal_miss_m"] == pytest.approx(np.linalg.norm(goal - profile.payload.goal[:2]), abs=1e-3)
    printed = capsys.readouterr().out
    assert "robot" in printed and f"payload path starts {plan['payload_start_miss_m']:.2f} m" in printed


def test_cli_rejects_bad_input_with_exit_2(tmp_path, capsys) -> None:
    assert main(["plan", str(tmp_path / "missing.toml"), "--out", str(tmp_path)]) == 2
    assert "no such profile" in capsys.readouterr().err
    text = open(PROFILE).read().replace('algorithm = "', 'algorithm = "Nope')
    (tmp_path / "bad.toml").write_text(text)
    assert main(["plan", str(tmp_path / "bad.toml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "planner.algorithm" in err and err.count("\n") == 1
    assert main(["plan", str(PROFILE), "--out", str(tmp_path / "empty"), "--algorithm", ""]) == 2  # not the default
    assert "--algorithm ''" in capsys.readouterr().err
    np.save(tmp_path / "dem.npy", np.zeros(3))
    text = open(PROFILE).read().replace('model = "synthetic_crater"', 'model = "file"\nfile = "dem.npy"')
    (tmp_path / "file.toml").write_text(text)
    assert main(["plan", str(tmp_path / "file.toml"), "--out", str(tmp_path)]) == 2
    assert "dem.npy" in capsys.readouterr().err


# --- API misuse: a ValueError naming the argument, before any planning ---


@pytest.mark.parametrize("keyword, value", [
    ("time_limit_s", -1.0), ("time_limit_s", 0.0), ("max_hop_m", 0.0), ("max_hop_m", float("nan")),
    ("robot_radius_m", -0.1), ("range_m", 0.0), ("projection_cell_m", float("inf")),
    ("max_separation_m", -2.5), ("min_spacing_m", -0.4), ("payload_swing_m", float("nan")),
    ("payload_retries", -1), ("payload_retries", 2.5), ("seed", -3),
])
def test_bad_settings_are_a_value_error_naming_the_argument(keyword, value) -> None:
    with pytest.raises(ValueError, match=rf"^{keyword} = {value!r}: must be") as caught:
        PlannerSettings(**{keyword: value})
    assert isinstance(caught.value, UserError)  # the CLI still prints it in one line, exit 2


def test_bad_payload_model_is_a_value_error_naming_the_argument() -> None:
    with pytest.raises(ValueError, match=r"^radius_m = 0\.0: must be a finite number > 0"):
        PayloadModel(radius_m=0.0)
    with pytest.raises(ValueError, match=r"^friction_n_s_m = nan"):
        PayloadModel(friction_n_s_m=float("nan"))


def test_non_finite_or_misshapen_positions_are_a_value_error_naming_the_argument(terrain) -> None:
    settings = PlannerSettings()
    bad = START.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"^start = .*nan.*: must be finite"):
        plan_team(terrain, bad, GOAL, settings, PAYLOAD)
    with pytest.raises(ValueError, match=r"^goal = .*inf.*: must be finite"):
        plan_team(terrain, START, GOAL + [0.0, np.inf], settings, PAYLOAD)
    with pytest.raises(ValueError, match=r"^start = .*: must be N x 2, not shape \(3, 3\)"):
        plan_team(terrain, np.zeros((3, 3)), GOAL, settings, PAYLOAD)
    with pytest.raises(ValueError, match=r"^payload_start_m = \[4\.0, nan\]: must be finite"):
        plan_team(terrain, START, GOAL, settings, PAYLOAD, (4.0, float("nan")))
    with pytest.raises(ValueError, match=r"both must be N x 2"):
        plan_team(terrain, START, GOAL[:2], settings, PAYLOAD)


def test_cli_still_reports_bad_planner_values_through_the_profile(tmp_path, capsys) -> None:
    text = open(PROFILE).read().replace("max_hop_m = 0.5", "max_hop_m = 0.0")
    (tmp_path / "hop.toml").write_text(text)
    assert main(["plan", str(tmp_path / "hop.toml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "planner.max_hop_m" in err and err.count("\n") == 1


# --- The payload at rest (issue 15): equilibrium, continuity, endpoints, landings that hold, turns ---


def test_on_the_plane_the_equilibrium_payload_is_the_kernel_statics_one() -> None:
    """On the paper's plane the formation is craterhaul.statics.formation_slots to the bit, and the payload
    under it rests where formation_slots was asked to put it (least-norm stretches, to their 1e-6 regulariser)."""
    from craterhaul.model import PhysicalConstants
    from craterhaul.profile import load_profile
    from craterhaul.statics import formation_slots, node_positions_body
    from craterhaul.terrain import slope_plane

    profile = load_profile("mission_profiles/climb_up_15deg.toml")
    constants = PhysicalConstants.from_profile(profile)
    payload = planner_module.payload_from_profile(profile)
    plane = slope_plane((0.0, 12.0), (0.0, 12.0), 0.05, profile.environment.slope_deg)
    statics = planner_module.PayloadStatics(plane, payload)
    target = np.array([6.0, 3.0])
    slots = formation_slots(target, node_positions_body(profile.robots.attach_angles_deg, 1.0), constants)
    robots, heading = statics.formation(tuple(target))
    assert heading == 0.0 and np.array_equal(robots, slots)
    rest, ok = statics.rest(slots, np.array([6.4, 2.5, 0.2]))  # from a guess well off it
    assert ok and np.allclose(rest, [6.0, 3.0, 0.0], atol=1e-6)
    # The tethers then hold the payload's weight along the slope exactly: M g sin(theta) up the slope.
    pulls = planner_module.tether_pulls(slots, statics.nodes, statics.constants, tuple(rest))
    env = profile.environment
    weight = profile.payload.mass_kg * env.gravity_m_s2 * np.sin(np.radians(env.slope_deg))
    assert np.allclose(-pulls.sum(axis=0), [0.0, weight], atol=1e-4)


def symmetric_valley(depth_m: float = 0.6, width_m: float = 2.0) -> Terrain:
    """A 15 deg slope (map frame) with a Gaussian valley about x = 6 running up it."""
    plane = tilted_plane((12.0, 12.0), 0.05, 15.0)
    x, _ = np.meshgrid(*plane.node_coordinates())
    # An odd footprint window (7 cells): an even one's average sits half a cell off its node.
    return Terrain(plane.heights - depth_m * np.exp(-((x - 6.0) / width_m) ** 2), 0.05, source="valley",
                   footprint_m=0.35)


def test_in_a_symmetric_valley_the_payload_rests_on_its_axis() -> None:
    valley = symmetric_valley()
    statics = planner_module.PayloadStatics(valley, PAYLOAD)
    team = formation((6.0, 4.0), REACH + 0.3, ANGLES)  # symmetric about the axis
    rest, ok = statics.rest(team, statics.guess(team))
    assert ok and rest[0] == pytest.approx(6.0, abs=1e-6) and rest[2] == pytest.approx(0.0, abs=1e-6)
    # Off the axis, the valley draws the payload back towards it: it rests between the team and the axis.
    shifted = team + [0.8, 0.0]
    off, ok = statics.rest(shifted, rest)
    assert ok and 6.0 < off[0] < 6.8


def test_the_payload_does_not_jump_where_the_towed_model_flipped_sides() -> None:
    """On the DEM with valleys and ridges: consecutive payload points closer than the hop length (the towed
    model flipped the payload across the team at every state there), and the ends where the profile says."""
    from craterhaul.profile import load_profile

    profile = load_profile(DEM_PROFILE)
    _, plan = planner_module.plan_from_profile(profile)
    jumps = np.linalg.norm(np.diff(plan.payload_path, axis=0), axis=1)
    assert jumps.max() == pytest.approx(plan.payload_max_jump_m) and jumps.max() < profile.planner.max_hop_m
    assert plan.payload_start_miss_m < 1e-4 and plan.payload_goal_miss_m < profile.mission.goal_tolerance_m
    assert np.allclose(plan.payload_path[0], profile.payload.start[:2], atol=1e-4)


def replay_landing_needs(terrain: Terrain, plan, payload: PayloadModel) -> list[float]:
    """Thrust each landing needs, replayed from the hop order with the payload resting after every landing."""
    statics = planner_module.PayloadStatics(terrain, payload)
    config = np.array([points[0] for points in plan.landings])
    state, _ = statics.rest(config, np.array([*plan.payload_path[0], np.radians(plan.payload_heading_deg[0])]))
    needs = []
    for robot, landing in plan.hop_order:
        config[robot] = plan.landings[robot][landing]
        state, ok = statics.rest(config, state)
        assert ok
        needs.append(statics.hold_need(config, robot, state))
    return needs


def test_every_landing_can_be_held_and_a_team_too_weak_gets_no_plan(terrain, planned, searches) -> None:
    settings, plan = planned
    needs = replay_landing_needs(terrain, plan, PAYLOAD)
    assert max(needs) <= settings.landing_hold_fraction * PAYLOAD.thrust_max_n + 1e-9
    assert max(needs) == pytest.approx(plan.landing_hold_n, rel=1e-6)
    # Thrust that holds the team at rest but not a robot that has hopped ahead of it: no plan, and why.
    # (8.6 N: the start's robots need up to 7.3 N, their tethers taken in 3-D over the walled slope's relief.)
    weak = dataclasses.replace(PAYLOAD, thrust_max_n=8.6)
    searches.clear()
    with pytest.raises(PlanningFailed, match=r"needs [0-9.]+ N (to hold|off the rock) .* over the [0-9.]+ N "
                       ) as caught:
        plan_team(terrain, START, GOAL, PlannerSettings(seed=3, payload_retries=1), weak, (4.0, 1.5))
    assert "the team found" in str(caught.value) and len(searches) >= 1
    # Weaker still, the start itself cannot be held: said before any search.
    searches.clear()
    with pytest.raises(PlanningFailed, match=r"^start: robot \d needs [0-9.]+ N to hold at its start"):
        plan_team(terrain, START, GOAL, PlannerSettings(seed=3), dataclasses.replace(PAYLOAD, thrust_max_n=4.5))
    assert searches == []


def test_the_formation_turns_with_the_fall_line_on_the_turning_profile() -> None:
    from craterhaul.profile import load_profile

    profile = load_profile(TURN_PROFILE)
    _, plan = planner_module.plan_from_profile(profile)
    assert abs(plan.turn_deg) >= 60.0
    assert np.abs(np.diff(plan.payload_heading_deg)).max() < 10.0  # turning along the way, not at once
    assert plan.payload_start_miss_m < 1e-4 and plan.payload_goal_miss_m < profile.mission.goal_tolerance_m
    # The goal formation faces across the slope: its robots' centroid sits off to the payload's up-valley side.
    offset = np.mean([points[-1] for points in plan.landings], axis=0) - plan.payload_path[-1]
    assert np.degrees(np.arctan2(offset[1], offset[0])) - 90.0 == pytest.approx(plan.payload_heading_deg[-1], abs=15)


def test_a_start_whose_payload_overlaps_an_obstacle_is_refused_before_any_search(terrain, searches) -> None:
    below_wall = rest_formation(terrain, (4.0, 6.0))  # robots above the wall, the payload resting on it
    with pytest.raises(UserError, match=r"^start: the payload resting at .* overlaps an obstacle"):
        plan_team(terrain, below_wall, GOAL, PlannerSettings(), PAYLOAD)
    edge = rest_formation(terrain, (4.0, 0.4))
    with pytest.raises(UserError, match=r"^start: the payload resting at .* overlaps an obstacle or the map's edge"):
        plan_team(terrain, edge, GOAL, PlannerSettings(), PAYLOAD)
    assert searches == []


def test_no_plan_is_exit_1_and_says_what_failed(tmp_path, capsys) -> None:
    text = open(DEM_PROFILE).read().replace("thrust_max_n = 15.0", "thrust_max_n = 4.0")
    dem = Path(DEM_PROFILE).resolve().parent / "valley_ridge.npz"
    (tmp_path / "weak.toml").write_text(text.replace('file = "valley_ridge.npz"', f'file = "{dem}"'))
    assert main(["plan", str(tmp_path / "weak.toml"), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("no plan: ") and "to hold" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()  # nothing written for a plan that does not exist


def test_the_plants_start_on_a_terrain_is_the_planners_and_on_the_plane_unchanged() -> None:
    from craterhaul.profile import load_profile
    from craterhaul.statics import initial_robot_positions
    from craterhaul.terrain import terrain_from_profile

    paper = load_profile("mission_profiles/climb_up_15deg.toml")
    assert np.array_equal(initial_robot_positions(paper, terrain_from_profile(paper)), initial_robot_positions(paper))
    profile = load_profile(TURN_PROFILE)
    terrain = terrain_from_profile(profile)
    start, _ = planner_module.team_endpoints(profile, terrain)
    assert np.array_equal(initial_robot_positions(profile, terrain)[:, :2], start)
