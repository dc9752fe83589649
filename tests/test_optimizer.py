"""Configuration design (issue 7): tether crossing, NSGA-II front quality, outputs, seeds, batching."""

from __future__ import annotations

import dataclasses
import itertools
import tomllib

import numpy as np
import pytest
from pymoo.indicators.hv import HV
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting

from craterhaul.cli import main
from craterhaul.profile import load_profile, profile_from_dict
from ground.config_fitness import (
    ClimbScores,
    ConfigurationFitness,
    FitnessSettings,
    _simulate_chunk,
    crossing_counts,
    genotype_angles,
    vartheta_deg,
)
from ground.optimizer import optimize_configuration


def short_profile(**optimizer) -> dict:
    """The paper's climb up, cut to four rounds on a small budget so a climb costs milliseconds."""
    return {"mission": {"name": "short_climb", "seed": 3, "time_limit_s": 12.0},
            "payload": {"start": [3.0, 2.0, 0.0], "goal": [3.0, 3.2, 0.0]},
            "robots": {"count": 3, "attach_angles_deg": [60.0, 90.0, 120.0]},
            "optimizer": {"node_angle_deg": 30.0, "fuel_budget_n_s": 30.0, "time_limit_s": 20.0,
                          "workers": 1, **optimizer}}


# ---------------------------------------------------------------------------------------------
# Tether crossing against brute force


def brute_force_cross(p0, p1, q0, q1) -> bool:
    """Solve p0 + t (p1 - p0) = q0 + u (q1 - q0); a proper crossing has t, u strictly inside (0, 1)."""
    matrix = np.column_stack([p1 - p0, q0 - q1])
    if abs(np.linalg.det(matrix)) < 1e-12:
        return False  # parallel (collinear overlaps do not occur for random points)
    t, u = np.linalg.solve(matrix, q0 - p0)
    return bool(0 < t < 1 and 0 < u < 1)


def test_crossing_counts_match_brute_force_geometry():
    rng = np.random.default_rng(7)
    batch, robots = 200, 6
    nodes = rng.uniform(-1, 1, (batch, robots, 2))
    positions = nodes + rng.uniform(-2, 2, (batch, robots, 2))
    active = rng.random((batch, robots)) < 0.8
    counts = crossing_counts(nodes, positions, active)
    expected = [sum(brute_force_cross(nodes[b, i], positions[b, i], nodes[b, j], positions[b, j])
                    for i, j in itertools.combinations(range(robots), 2) if active[b, i] and active[b, j])
                for b in range(batch)]
    assert counts.tolist() == expected
    assert sum(expected) > 50  # the draw exercises crossings, not only disjoint tethers


def test_radial_formation_never_crosses_and_vartheta_is_the_angle_from_minus_y():
    angles = np.arange(0, 360, 15.0)
    nodes = np.column_stack([np.cos(np.radians(angles)), np.sin(np.radians(angles))])[None]
    assert crossing_counts(nodes, 2.3 * nodes, np.ones((1, 24), bool))[0] == 0
    robots = np.array([[[1.0, 3.0], [3.0, 3.0]]])
    # CM (2, 3) to CG (2, 1) points along -y: 0 deg; to CG (4, 3): 90 deg.
    assert vartheta_deg(robots, np.array([[2.0, 1.0]]), np.ones((1, 2), bool))[0] == pytest.approx(0.0)
    assert vartheta_deg(robots, np.array([[4.0, 3.0]]), np.ones((1, 2), bool))[0] == pytest.approx(90.0)


# ---------------------------------------------------------------------------------------------
# NSGA-II against enumeration, with a stand-in objective


def stand_in(genotypes: np.ndarray) -> ClimbScores:
    """A cheap deterministic eq. 10 look-alike over alpha = 30 deg genotypes (no simulation)."""
    genotypes = np.asarray(genotypes, dtype=bool)
    angles = np.radians(np.arange(genotypes.shape[1]) * 30.0)
    count = genotypes.sum(axis=1)
    scores = ClimbScores.empty(len(genotypes))
    scores.distance_m[:] = genotypes @ np.sin(angles) * 2.0 - 0.3 * count**1.5
    scores.theta_max_deg[:] = np.abs(genotypes @ np.cos(angles)) * 20 + 60.0 / np.maximum(count, 1)
    scores.theta_mean_deg[:] = np.abs(genotypes @ np.cos(2 * angles)) * 10 + count
    # Infeasible: two robots on neighbouring nodes (a stand-in for crossing tethers).
    scores.crossing_pair_s[:] = np.sum(genotypes & np.roll(genotypes, 1, axis=1), axis=1)
    return scores


def front_objectives(scores: ClimbScores, genotypes: np.ndarray) -> np.ndarray:
    feasible = (scores.crossing_pair_s <= 0) & (genotypes.sum(axis=1) >= 1)
    F = np.column_stack([-scores.distance_m, scores.theta_max_deg, scores.theta_mean_deg])[feasible]
    return F[NonDominatedSorting().do(F, only_non_dominated_front=True)]


def test_nsga2_reaches_95_percent_of_the_enumerated_front_hypervolume():
    profile = profile_from_dict(short_profile())
    every = np.array(list(itertools.product([False, True], repeat=12)))
    true_front = front_objectives(stand_in(every), every)
    reference = np.column_stack([-stand_in(every).distance_m, stand_in(every).theta_max_deg,
                                 stand_in(every).theta_mean_deg]).max(axis=0) + 1.0
    result = optimize_configuration(profile, evaluate=stand_in)
    found = np.column_stack([-result.objectives[:, 0], result.objectives[:, 1], result.objectives[:, 2]])
    indicator = HV(ref_point=reference)
    ratio = indicator(found) / indicator(true_front)
    assert ratio >= 0.95, f"hypervolume ratio {ratio:.3f}"
    assert result.evaluations <= 50 * 21


def test_same_seed_same_front_and_another_seed_runs():
    profile = profile_from_dict(short_profile(generations=8, population=20))
    first = optimize_configuration(profile, evaluate=stand_in)
    again = optimize_configuration(profile, evaluate=stand_in)
    assert np.array_equal(first.genotypes, again.genotypes)
    assert np.array_equal(first.fitness, again.fitness)
    other = optimize_configuration(dataclasses.replace(profile, mission=dataclasses.replace(profile.mission, seed=4)),
                                   evaluate=stand_in)
    assert other.seed != first.seed


# ---------------------------------------------------------------------------------------------
# Simulated climbs


def test_batched_fitness_equals_running_alone():
    profile = profile_from_dict(short_profile())
    settings = FitnessSettings.from_profile(profile)
    rng = np.random.default_rng(11)
    others = [sorted(rng.choice(12, 3, replace=False) * 30.0) for _ in range(3)]
    target = [60.0, 90.0, 150.0]
    alone = _simulate_chunk(settings, [target], 3, 1)
    together = _simulate_chunk(settings, others[:1] + [target] + others[1:], 3, 4)
    for name in ClimbScores.__dataclass_fields__:
        assert getattr(together, name)[1] == pytest.approx(getattr(alone, name)[0], rel=1e-9, abs=1e-9), name
    # Padding robots (a 3-robot team in a 4-robot system) exert nothing either.
    padded = _simulate_chunk(settings, [target], 4, 1)
    assert padded.distance_m[0] == pytest.approx(alone.distance_m[0], abs=1e-9)
    assert padded.fuel_n_s[0] == pytest.approx(alone.fuel_n_s[0], abs=1e-9)


def test_simulated_climb_scores_a_holding_team_and_a_team_that_cannot_hold():
    profile = profile_from_dict(short_profile(fuel_budget_n_s=200.0, time_limit_s=60.0))
    with ConfigurationFitness(profile, workers=1) as fitness:
        genotypes = np.zeros((3, 12), dtype=bool)
        genotypes[0, [2, 3, 4]] = True   # 60, 90, 120 deg: the paper's team
        genotypes[1, [9]] = True         # 270 deg: one robot below the payload
        scores = fitness.evaluate(genotypes)
    assert genotype_angles(genotypes[0], 30.0) == [60.0, 90.0, 120.0]
    assert scores.reached_goal[0] and scores.distance_m[0] == pytest.approx(1.2, abs=0.1)
    assert scores.theta_max_deg[0] < 15.0 and scores.crossing_pair_s[0] == 0.0
    assert scores.theta_max_deg[1] > 90.0   # the payload starts above the robot
    assert scores.distance_m[2] == 0.0 and scores.theta_max_deg[2] == 180.0  # no robot: not simulated


def test_cli_writes_outputs_and_best_toml_runs(tmp_path):
    profile_path = tmp_path / "short.toml"
    from craterhaul.profile import dump_toml

    profile_path.write_text(dump_toml(short_profile()))
    out = tmp_path / "out"
    code = main(["optimize", str(profile_path), "--out", str(out), "--generations", "2", "--population", "8",
                 "--quiet"])
    assert code == 0
    for name in ("pareto.json", "pareto.csv", "best.toml", "fitness.png"):
        assert (out / name).stat().st_size > 0
    best = load_profile(out / "best.toml")
    raw = tomllib.loads((out / "best.toml").read_text())
    assert best.robots.count == len(best.robots.attach_angles_deg) == raw["robots"]["count"]
    assert set(best.robots.attach_angles_deg) <= set(np.arange(0, 360, 30.0))
    from craterhaul.mission import run_mission

    result = run_mission(best)
    assert result.summary["sim_time_s"] > 0
    assert main(["optimize", str(profile_path), "--out", str(out), "--population", "2"]) == 2
