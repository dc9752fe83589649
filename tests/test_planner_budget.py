"""The planner's search budget (planner.search_budget): a count of steps, not the wall clock, decides what a
search finds, so a query plans the same on a quiet machine and a busy one; planner.time_limit_s is only a
wall-clock guard, and its message says so."""

from __future__ import annotations

import dataclasses
import math
import time
import types
from pathlib import Path

import numpy as np
import pytest

import ground.planner as planner_module
from craterhaul.app.cli import main
from craterhaul.profile import ProfileError, load_profile, profile_from_dict
from craterhaul.terrain import terrain_from_profile
from ground.planner import PlannerSettings, PlanningFailed, plan_team

TURN_PROFILE = Path("mission_profiles/valley_turn.toml")
BURN_S = 5e-5  # a slowed validity check costs this much more: a machine many times busier


@pytest.fixture(scope="module")
def query():
    """The turning profile's own traverse as plan_team arguments (terrain, start, goal, settings, payload, ends)."""
    profile = load_profile(TURN_PROFILE)
    terrain = terrain_from_profile(profile)
    start, goal = planner_module.team_endpoints(profile, terrain)
    # A guard far beyond any slowdown here: only the budget may decide.
    settings = dataclasses.replace(planner_module.settings_from_profile(profile), time_limit_s=3600.0)
    return (terrain, start, goal, settings, planner_module.payload_from_profile(profile),
            tuple(profile.payload.start[:2]), tuple(profile.payload.goal[:2]))


def plan(query, **changes):
    terrain, start, goal, settings, payload, payload_start, payload_goal = query
    return plan_team(terrain, start, goal, dataclasses.replace(settings, **changes), payload, payload_start,
                     payload_goal)


@pytest.fixture
def slowed(monkeypatch) -> list[int]:
    """Every validity check burns BURN_S of CPU first (a busy loop, not a sleep); counts the slowed checks."""
    calls: list[int] = []
    make_checker = planner_module.TeamSpace.make_checker

    def slow_checker(self, *args):
        check = make_checker(self, *args)

        def slow(state) -> bool:
            calls.append(1)
            until = time.perf_counter() + BURN_S
            while time.perf_counter() < until:
                pass
            return check(state)

        return slow

    monkeypatch.setattr(planner_module.TeamSpace, "make_checker", slow_checker)
    return calls


def same_plan(a, b) -> bool:
    return (np.array_equal(a.team_path, b.team_path) and a.hop_order == b.hop_order
            and all(np.array_equal(x, y) for x, y in zip(a.landings, b.landings, strict=True))
            and np.array_equal(a.payload_path, b.payload_path) and a.steps == b.steps)


@pytest.fixture(scope="module")
def quiet(query):
    """The traverse planned at full speed (module scope: before any test's slowdown)."""
    return plan(query)


def test_a_slowed_run_plans_the_same_even_on_a_budget_just_large_enough(query, quiet, slowed) -> None:
    assert slowed == []  # made before the slowdown
    needed = sum(quiet.steps.values())
    assert quiet.attempts == 1 and 0 < needed < PlannerSettings().search_budget
    # Just large enough: the search's and the simplifier's steps, and a budget whose simplifier share
    # (SIMPLIFY_SHARE of it) holds the simplifier's steps.
    needed = max(needed, math.ceil(quiet.steps["simplify"] / planner_module.SIMPLIFY_SHARE))
    busy = plan(query, search_budget=needed)  # every check slowed, and not one step to spare
    assert len(slowed) > 1000
    assert same_plan(quiet, busy)


def test_a_budget_too_small_is_no_plan_naming_the_budget(query, quiet) -> None:
    half = quiet.steps["solve"] // 2  # the same search, stopped half-way to the path it found
    with pytest.raises(PlanningFailed, match=f"planner.search_budget = {half} steps") as caught:
        plan(query, search_budget=half)
    assert "\n" not in str(caught.value)


def test_the_wall_clock_guard_is_named_apart_from_the_budget(query, monkeypatch) -> None:
    # A clock that runs a second a reading: the 5 s guard ends the search in a few steps, however large the budget.
    ticks = iter(range(10**9))
    monkeypatch.setattr(planner_module, "time", types.SimpleNamespace(perf_counter=lambda: float(next(ticks))))
    with pytest.raises(PlanningFailed, match="wall-clock guard planner.time_limit_s = 5 s") as caught:
        plan(query, time_limit_s=5.0)
    assert "search_budget" in str(caught.value) and "\n" not in str(caught.value)


def test_cli_budget_too_small_exits_1_with_one_line(tmp_path, capsys) -> None:
    text = TURN_PROFILE.read_text().replace("[planner]\n", "[planner]\nsearch_budget = 50\n", 1)
    dem = TURN_PROFILE.resolve().parent / "broad_valley.npz"
    assert "search_budget = 50" in text
    (tmp_path / "tight.toml").write_text(text.replace('file = "broad_valley.npz"', f'file = "{dem}"'))
    assert main(["plan", str(tmp_path / "tight.toml"), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("no plan: ") and "planner.search_budget = 50 steps" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("value, says", [(0, "must be >= 1"), (2.5, "must be an integer")])
def test_bad_budget_in_a_profile_names_the_key(value, says) -> None:
    with pytest.raises(ProfileError, match=f"planner.search_budget = {value}: {says}"):
        profile_from_dict({"planner": {"search_budget": value}})
