"""Configuration design (issue 7): tether crossing, NSGA-II front quality, outputs, seeds, batching."""

from __future__ import annotations

import dataclasses
import itertools
import math
import shutil
import tomllib

import numpy as np
import pytest
from pymoo.indicators.hv import HV
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting

from craterhaul.app.cli import main
from craterhaul.app.config_fitness import (
    DONE,
    FLY,
    PADDING_CAPACITY_N,
    SETTLE,
    ClimbScores,
    ConfigurationFitness,
    FitnessSettings,
    TeamSetup,
    genotype_angles,
    simulate_batch,
)
from craterhaul.app.fitness_climb import (
    ACCUMULATORS,
    SETTING_NAMES,
    CarryLayout,
    frame_functions,
    hop_reference,
    segments_cross,
)
from craterhaul.app.optimizer import optimize_configuration
from craterhaul.model import InputLayout, PhysicalConstants, StateLayout
from craterhaul.profile import load_profile, profile_from_dict
from craterhaul.statics import initial_robot_positions, rest_penetration
from fsw.controller import POSITION_GAIN_N_M, VELOCITY_GAIN_N_S_M
from sim_hil.batch import BatchDynamics


def tether_pairs(robots: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(robots, k=1)


def crossing_counts(node_xy: np.ndarray, robot_xy: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Number of crossing tether pairs per system: nodes, robots (B x N x 2), active robots (B x N)."""
    first, second = tether_pairs(node_xy.shape[1])
    if len(first) == 0:
        return np.zeros(len(node_xy), dtype=int)

    def point(array, robots):
        return array[:, robots, 0], array[:, robots, 1]

    cross = segments_cross(point(node_xy, first), point(robot_xy, first), point(node_xy, second),
                           point(robot_xy, second))
    return np.sum(cross & active[:, first] & active[:, second], axis=1)


def vartheta_deg(robot_xy: np.ndarray, payload_xy: np.ndarray, active: np.ndarray) -> np.ndarray:
    """vartheta (B): angle between -y and the line from the robots' centre of mass to the payload's CG."""
    weights = active.astype(float)
    centre = np.einsum("bn,bnk->bk", weights, robot_xy) / np.maximum(weights.sum(axis=1), 1.0)[:, None]
    line = payload_xy - centre
    return np.degrees(np.arctan2(np.abs(line[:, 0]), -line[:, 1]))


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


def test_native_samples_match_crossing_counts_and_vartheta():
    rng = np.random.default_rng(3)
    robots = 6
    _, after = frame_functions(robots)
    layout = CarryLayout(robots)
    sl, xs, us = layout.slices(), StateLayout(robots).slices(), InputLayout(robots).slices()
    total = 0
    for _ in range(100):
        carry = np.zeros(layout.size)
        nodes = rng.uniform(-1, 1, (robots, 2))
        r = np.column_stack([rng.uniform(-2, 2, (robots, 2)), np.zeros(robots)])
        R, phi = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0]), rng.uniform(-np.pi, np.pi)
        active = rng.random(robots) < 0.8
        carry[sl["x"].start + xs["r"].start:sl["x"].start + xs["r"].stop] = r.ravel()
        carry[sl["x"].start + xs["R"].start:sl["x"].start + xs["R"].stop] = R
        carry[sl["x"].start + xs["phi"].start] = phi
        carry[sl["u"].start + us["nodes"].start:sl["u"].start + us["nodes"].stop] = nodes.ravel()
        carry[sl["active"]] = active
        carry[sl["acc"].start + ACCUMULATORS.index("running")] = 1.0
        carry[sl["settings"].start + SETTING_NAMES.index("frame_dt")] = 1.0
        sampled = np.asarray(after(carry)).ravel()[sl["acc"]]
        rotation = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        node_xy = (R[:2] + nodes @ rotation.T)[None]
        expected = crossing_counts(node_xy, r[None, :, :2], active[None])[0]
        assert sampled[ACCUMULATORS.index("crossing")] == expected
        assert sampled[ACCUMULATORS.index("theta_sum")] == pytest.approx(
            vartheta_deg(r[None, :, :2], R[None, :2], active[None])[0], abs=1e-9)
        total += expected
    assert total > 20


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
    alone = simulate_batch(settings, [target], 3, 1)
    together = simulate_batch(settings, others[:1] + [target] + others[1:], 3, 4)
    for name in ClimbScores.__dataclass_fields__:
        assert getattr(together, name)[1] == pytest.approx(getattr(alone, name)[0], rel=1e-9, abs=1e-9), name
    # Padding robots (a 3-robot team in a 4-robot system) exert nothing either.
    padded = simulate_batch(settings, [target], 4, 1)
    assert padded.distance_m[0] == pytest.approx(alone.distance_m[0], abs=1e-9)
    assert padded.fuel_n_s[0] == pytest.approx(alone.fuel_n_s[0], abs=1e-9)


# The per-frame loop the native climb replaced (kept here as its specification).


def per_frame_reference(settings: FitnessSettings, configurations: list[list[float]], robots: int, batch: int
                        ) -> ClimbScores:
    """The fitness climb as it was written first: the gait in numpy, one control frame per Python step,
    on `sim_hil.batch.BatchDynamics`. The native climb must reproduce it."""
    c = settings.constants
    real = len(configurations)
    team = TeamSetup.of(settings, configurations, robots, batch)  # their results are dropped for padding
    counts, active, nodes = team.counts, team.active, team.nodes
    start, heading, rounds = team.start, team.heading, team.gaits[0].rounds

    d = BatchDynamics(robots, batch, settings.physics_dt_s, settings.substeps_for(robots))
    calls_per_frame = settings.steps_per_frame // d.substeps
    robot_z, payload_z = -rest_penetration(c.robot_mass, c), -rest_penetration(c.payload_mass, c)
    r, v, R = d.view("r"), d.view("v"), d.view("R")
    phi, hold = d.view("phi"), d.view("hold")
    slots = team.slots(0)
    r[:, :, :2], r[:, :, 2] = slots, robot_z
    R[:] = [start[0], start[1], payload_z]
    hold[:] = 1.0
    d.anchor[:] = slots
    d.nodes[:] = nodes
    d.capacity[:] = np.where(active, settings.capacity_n, PADDING_CAPACITY_N)
    d.constants[:] = c.as_vector()
    pad_b, pad_i = np.nonzero(~active)

    phase = np.full(batch, SETTLE)
    phase_start = np.zeros(batch)
    hopper = np.zeros(batch, dtype=int)
    round_index = np.ones(batch, dtype=int)
    final_settle = np.zeros(batch, dtype=bool)
    hop_from, hop_to = np.zeros((batch, 3)), np.zeros((batch, 3))
    fuel = np.zeros(batch)
    theta_sum, theta_max, samples = np.zeros(batch), np.zeros(batch), np.zeros(batch)
    crossing = np.zeros(batch)
    stop_time = np.full(batch, settings.time_limit_s)
    hops = np.zeros(batch, dtype=int)
    final_xy = np.zeros((batch, 2))
    reached = np.zeros(batch, dtype=bool)
    gravity = c.gravity_vector
    tau, dt = settings.hop_duration_s, settings.control_period_s
    frames = int(math.ceil(settings.time_limit_s / dt))

    def stop(which: np.ndarray, now: float) -> None:
        phase[which] = DONE
        stop_time[which] = now
        final_xy[which] = R[which, :2]
        d.thrust[which] = 0.0

    for frame in range(frames):
        now = frame * dt
        if len(pad_b):
            # Padding robots ride on the payload's centre so their slack tethers never pull.
            r[pad_b, pad_i, :2] = R[pad_b, :2]
            v[pad_b, pad_i] = 0.0
            d.anchor[pad_b, pad_i] = R[pad_b, :2]
        # Gait transitions, each for the systems whose moment it is.
        landed = np.flatnonzero((phase == FLY) & (now - phase_start >= tau - 1e-9))
        if len(landed):
            who = hopper[landed]
            d.thrust[landed, who] = 0.0
            hold[landed, who] = 1.0
            d.anchor[landed, who] = r[landed, who, :2]
            hops[landed] += 1
            hopper[landed] += 1
            wrapped = landed[hopper[landed] >= counts[landed]]
            hopper[wrapped] = 0
            round_index[wrapped] += 1
            final_settle[wrapped[round_index[wrapped] > rounds]] = True
            phase[landed], phase_start[landed] = SETTLE, now
        settled = np.flatnonzero((phase == SETTLE) & (now - phase_start >= settings.settle_s - 1e-9))
        if len(settled):
            finished = settled[final_settle[settled]]
            reached[finished] = True
            stop(finished, now)
            go = settled[~final_settle[settled]]
            who = hopper[go]
            hold[go, who] = 0.0
            hop_from[go] = r[go, who]
            hop_to[go, :2] = [team.gaits[b].landing(i, round_index[b]) for b, i in zip(go, who, strict=True)]
            hop_to[go, 2] = robot_z
            phase[go], phase_start[go] = FLY, now

        flying = np.flatnonzero(phase == FLY)
        if len(flying):
            who = hopper[flying]
            s = np.clip((now - phase_start[flying]) / tau, 0.0, 1.0)
            plans = [hop_reference(s[k], hop_from[b], hop_to[b], tau, settings.clearance_m)
                     for k, b in enumerate(flying)]
            plan_r, plan_v, plan_a = (np.array([plan[part] for plan in plans]) for part in range(3))
            # The tether force along the planned path, towards the true node (payload held still).
            angle = phi[flying, 0]
            cos, sin = np.cos(angle), np.sin(angle)
            node = nodes[flying, who]
            arm = np.column_stack([cos * node[:, 0] - sin * node[:, 1], sin * node[:, 0] + cos * node[:, 1]])
            node_r = np.column_stack([R[flying, :2] + arm, R[flying, 2]])
            line = node_r - plan_r
            length = np.maximum(np.linalg.norm(line, axis=1), 1e-9)
            rate = -np.einsum("bk,bk->b", line, plan_v) / length
            stretch = length - c.tether_rest_length
            tension = np.where(stretch > 0,
                               np.maximum(0.0, c.tether_stiffness * stretch + c.tether_damping * rate), 0.0)
            tether = tension[:, None] * line / length[:, None]
            thrust = (c.robot_mass * (plan_a - gravity) - tether
                      + POSITION_GAIN_N_M * (plan_r - r[flying, who])
                      + VELOCITY_GAIN_N_S_M * (plan_v - v[flying, who]))
            magnitude = np.linalg.norm(thrust, axis=1)
            scale = np.minimum(1.0, settings.thrust_max_n / np.maximum(magnitude, 1e-12))
            d.thrust[flying, who] = thrust * scale[:, None]
            fuel[flying] += magnitude * scale * dt
            spent = flying[fuel[flying] >= settings.fuel_budget_n_s]
            if len(spent):
                stop(spent, now + dt)

        for _ in range(calls_per_frame):
            d.advance()

        running = phase != DONE
        if not running.any():
            break
        robot_xy = r[:, :, :2]
        theta = vartheta_deg(robot_xy, R[:, :2], active)
        theta_sum += np.where(running, theta, 0.0)
        samples += running
        theta_max = np.where(running, np.maximum(theta_max, theta), theta_max)
        cos, sin = np.cos(phi[:, 0])[:, None], np.sin(phi[:, 0])[:, None]
        node_xy = np.stack([R[:, None, 0] + cos * nodes[..., 0] - sin * nodes[..., 1],
                            R[:, None, 1] + sin * nodes[..., 0] + cos * nodes[..., 1]], axis=-1)
        crossing += np.where(running, crossing_counts(node_xy, robot_xy, active), 0) * dt
    else:
        still = np.flatnonzero(phase != DONE)
        stop(still, settings.time_limit_s)

    distance = (final_xy - start) @ heading
    scores = ClimbScores(distance_m=distance, theta_max_deg=theta_max,
                         theta_mean_deg=theta_sum / np.maximum(samples, 1), crossing_pair_s=crossing,
                         fuel_n_s=fuel, sim_time_s=stop_time, hops=hops.astype(float), reached_goal=reached)
    keep = np.arange(real)
    result = ClimbScores.empty(real)
    result.take(keep, scores, keep)
    return result


def test_native_climb_reproduces_the_per_frame_python_gait():
    # Two holding teams, a lone robot below the payload and a team padded from two to three robots.
    profile = profile_from_dict(short_profile(fuel_budget_n_s=50.0, time_limit_s=22.0))
    settings = FitnessSettings.from_profile(profile)
    teams = [[60.0, 90.0, 120.0], [0.0, 90.0, 180.0], [270.0], [90.0, 150.0]]
    native = simulate_batch(settings, teams, 3, 4)
    reference = per_frame_reference(settings, teams, 3, 4)
    for name in ClimbScores.__dataclass_fields__:
        assert getattr(native, name) == pytest.approx(getattr(reference, name), rel=1e-9, abs=1e-9), name
    # All three stops occur: the goal, the fuel budget and the time limit.
    assert native.reached_goal[2] and native.fuel_n_s[3] >= 50.0 and native.sim_time_s[0] == 22.0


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


def test_cli_writes_outputs_and_best_toml_runs(tmp_path, capsys):
    profile_path = tmp_path / "short.toml"
    from craterhaul.profile import dump_toml, profile_to_dict

    profile_path.write_text(dump_toml(profile_to_dict(profile_from_dict(short_profile()))))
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
    from craterhaul.app.mission import run_mission

    result = run_mission(best)
    assert result.summary["sim_time_s"] > 0
    assert main(["optimize", str(profile_path), "--out", str(out), "--population", "2"]) == 2
    # A flag meets the profile's own bounds (optimizer.workers <= 64), and nothing is written.
    capsys.readouterr()
    assert main(["optimize", str(profile_path), "--out", str(tmp_path / "many"), "--workers", "99"]) == 2
    assert "--workers 99: must be >= 1 and <= 64" in capsys.readouterr().err
    assert not (tmp_path / "many").exists()


# ---------------------------------------------------------------------------------------------
# The fitness climb against `simulate` (craterhaul.app.mission), on the same configurations


def mission_scores(profile, monkeypatch) -> dict:
    """f1, f2, f3, fuel and hops of an in-process `simulate` run, from its per-frame truth (every robot in
    the CM) and its flight software's fuel counters."""
    from craterhaul.app import mission

    teams = []
    make = mission.make_flight_software
    monkeypatch.setattr(mission, "make_flight_software", lambda p: teams.append(make(p)) or teams[-1])
    result = mission.run_mission(profile, record_every=1)
    assert result.summary["end"] == "complete"
    start, goal = np.asarray(profile.payload.start[:2]), np.asarray(profile.payload.goal[:2])
    distance = (result.payload_positions[-1, :2] - start) @ (goal - start) / np.linalg.norm(goal - start)
    robots = result.robot_positions[:, :, :2]
    theta = vartheta_deg(robots, result.payload_positions[:, :2], np.ones(robots.shape[:2], dtype=bool))
    return {"distance": float(distance), "theta_max": float(theta.max()), "theta_mean": float(theta.mean()),
            "fuel": sum(robot.impulse_used_n_s for robot in teams[-1]), "hops": result.summary["hops"]}


def distance_bound_m(profile) -> float:
    """How far short of `simulate`'s f1 the fitness may stop: it ends hop.settle_s after the last landing,
    `simulate` once the payload is at rest. The payload (mass M, viscous friction mu_v) relaxes towards
    its last waypoint no slower than the envelope exp(-mu_v t / 2M) of its damped tether mode, from at
    most one step away; plus 1 cm of landing error (PD on an estimate against PD on truth)."""
    c = PhysicalConstants.from_profile(profile)
    decay = math.exp(-c.payload_friction * profile.hop.settle_s / (2 * c.payload_mass))
    return profile.hop.step_m * decay + 0.01


def vartheta_bound_deg(profile) -> float:
    """How far the two vartheta may differ: both runs pass through the same gripped formations (same gait,
    same slots); between them one robot hops about a step (closed-form path against eq. 9's), which moves
    the team's centre of mass by at most step / N, seen from the payload at the formation's reach."""
    robots = initial_robot_positions(profile)[:, :2]
    reach = float(np.linalg.norm(robots.mean(axis=0) - np.asarray(profile.payload.start[:2])))
    return math.degrees(math.atan2(profile.hop.step_m / len(robots), reach))


# The fuel the fitness leaves out: the grip sequence's holding thrust (the tether's pull plus m g sin theta,
# about 2 N) over the ramp's start plus half the ramp (0.15 + 0.15 s), some 0.6 N s of the 6 N s a hop
# costs. Measured 9-10 % on the four teams; the bound allows twice that, and 2 % the other way for the
# closed-form path against eq. 9's.
FUEL_RATIO_BOUNDS = (0.8, 1.02)


@pytest.mark.slow  # whole in-process climbs to compare with
def test_fitness_agrees_with_simulate_within_the_physical_bounds(monkeypatch):
    """Four teams (three above the payload, one alone) climb the short profile to its goal both ways."""
    teams = [[60.0, 90.0, 120.0], [90.0], [30.0, 90.0, 150.0], [60.0, 120.0]]
    base = short_profile(fuel_budget_n_s=1000.0, time_limit_s=120.0)
    profiles = [profile_from_dict({**base, "robots": {"count": len(team), "attach_angles_deg": team},
                                   "mission": {**base["mission"], "time_limit_s": 120.0}}) for team in teams]
    fitness = simulate_batch(FitnessSettings.from_profile(profiles[0]), teams, 3, 4)
    assert fitness.reached_goal.all()
    for k, profile in enumerate(profiles):
        simulated = mission_scores(profile, monkeypatch)
        assert fitness.hops[k] == simulated["hops"], teams[k]  # the same gait: the same hops to the goal
        assert abs(fitness.distance_m[k] - simulated["distance"]) <= distance_bound_m(profile), teams[k]
        bound = vartheta_bound_deg(profile)
        for name in ("theta_max", "theta_mean"):
            assert abs(getattr(fitness, f"{name}_deg")[k] - simulated[name]) <= bound, (teams[k], name)
        ratio = fitness.fuel_n_s[k] / simulated["fuel"]
        assert FUEL_RATIO_BOUNDS[0] <= ratio <= FUEL_RATIO_BOUNDS[1], (teams[k], ratio)


def test_a_first_run_says_it_compiles_and_a_second_does_not(tmp_path, monkeypatch):
    from craterhaul.app import fitness_climb

    monkeypatch.setenv("CRATERHAUL_CACHE", str(tmp_path))  # an empty disk cache: a first run
    fitness_climb.climb_function.cache_clear()
    profile = profile_from_dict(short_profile(fuel_budget_n_s=5.0))
    genotype = np.zeros((1, 12), dtype=bool)
    genotype[0, 3] = True
    notices: list[str] = []
    with ConfigurationFitness(profile, workers=1, notice=notices.append) as fitness:
        first = fitness.evaluate(genotype)
    assert len(notices) == 2, notices
    assert notices[0].startswith("compiling the fitness climb for team sizes 1 (first run only, ~")
    assert notices[1].startswith("fitness climb compiled in ")
    assert any(tmp_path.rglob("fit_n1_*.so")) == bool(shutil.which("gcc") or shutil.which("cc"))
    fitness_climb.climb_function.cache_clear()
    notices.clear()
    with ConfigurationFitness(profile, workers=1, notice=notices.append) as fitness:
        again = fitness.evaluate(genotype)
    if any(tmp_path.rglob("fit_n1_*.so")):
        assert notices == []
    assert again.distance_m[0] == first.distance_m[0]
