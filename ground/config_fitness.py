"""Fitness of team configurations (paper section VII, eq. 10) by simulating their climbs together.

A configuration is a genotype of m = 360 / alpha bits, bit j set when a robot is tethered to rim
node j (at angle j * alpha from the payload's x axis; robot order = node order). Its climb runs on
the plant's own dynamics (`sim_hil.batch.BatchDynamics`, eq. 1-4 and 8) beside every other
configuration of the population, with a vectorised version of the flight software's gait:

* one robot hops at a time, in node order, round after round; in round k every robot lands at its
  formation slot for waypoint R_k (`fsw.gait.Gait` waypoints, `sim_hil.statics.formation_slots`);
* a hop is the closed-form rest-to-rest minimum-effort path (in-plane acceleration linear in time,
  the cubic blend that minimises the integral of |a|^2) plus a quartic lift to `hop.clearance_m`,
  flown with feed-forward thrust m a - m f_g - f_t (the eq. 2 tether force along the planned path
  to the true node) and the flight software's PD gains on the plant's true state: fitness runs
  act on truth, there is no estimator, sensor noise or fault injection;
* grips engage and release at once by writing `hold`, `anchor` and `capacity` (no actuation delay,
  every grip catches with `grip.capacity_n`); a robot whose spines slip stays free until its turn;
* the next robot releases `hop.settle_s` after the last landing.

Each system stops when its fuel (the impulse integral of |T| dt over all its robots, N s: what a
cold-gas thruster's propellant mass is proportional to) reaches the budget, when its time limit
passes, or when the last round has settled. Objectives (eq. 10):
  f1 the payload's progress from R_0 towards the goal (projection on the unit start-goal vector,
     so sliding away scores negative, not as distance), metres, to maximise;
  f2, f3 the largest and the mean vartheta over the run, the angle between -y and the line from the
     robots' centre of mass to the payload's centre, degrees, to minimise;
constraint: tether-crossing time, the integral over the run of the number of crossing tether pairs
(each tether the straight segment from its rim node to its robot, projected on the plane), pair
seconds; a configuration is feasible when it is 0.

Systems are grouped by robot count, padded up to a few fixed counts and batch sizes so that only a
handful of native shapes is ever compiled. Padding robots have their node at the payload's centre
and are kept on it (gripped at its position, tether slack), so they exert nothing.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from craterhaul.profile import Profile
from fsw.flight_software import POSITION_GAIN_N_M, VELOCITY_GAIN_N_S_M
from fsw.gait import Gait
from sim_hil.batch import BatchDynamics
from sim_hil.model import PhysicalConstants
from sim_hil.statics import equilibrium_stretches, formation_slots, node_positions_body, rest_penetration

# Robot counts and batch sizes systems are padded up to: every pair is one compiled shape.
ROBOT_BUCKETS = (1, 2, 3, 4, 5, 6, 8, 12, 16, 24, 32, 48, 64)
BATCH_SIZES = (4, 16)
# Native code size (and compile time, about 0.06 s per robot-substep) grows with robots x substeps:
# bigger teams take fewer physics steps per call.
ROBOT_SUBSTEPS_PER_CALL = 16
# Grip capacity of padding robots: they must never slip.
PADDING_CAPACITY_N = 1.0e9

SETTLE, FLY, DONE = 0, 1, 2


@dataclass(frozen=True)
class FitnessSettings:
    """Everything a fitness climb depends on, taken from the profile."""

    start: tuple[float, float]
    goal: tuple[float, float]
    step_m: float
    payload_radius_m: float
    constants: PhysicalConstants
    thrust_max_n: float
    hop_duration_s: float
    clearance_m: float
    settle_s: float
    capacity_n: float
    physics_dt_s: float
    control_period_s: float
    substeps: int                   # the most physics steps per native call
    fuel_budget_n_s: float
    time_limit_s: float

    @classmethod
    def from_profile(cls, profile: Profile) -> FitnessSettings:
        sim, optimizer = profile.simulation, profile.optimizer
        ratio = int(round(sim.physics_rate_hz / sim.fsw_rate_hz))
        # The largest divisor of the frame's physics steps that fits in one native call.
        substeps = max(k for k in range(1, min(ratio, optimizer.physics_substeps) + 1) if ratio % k == 0)
        return cls(start=tuple(profile.payload.start[:2]), goal=tuple(profile.payload.goal[:2]),
                   step_m=profile.hop.step_m, payload_radius_m=profile.payload.radius_m,
                   constants=PhysicalConstants.from_profile(profile), thrust_max_n=profile.robots.thrust_max_n,
                   hop_duration_s=profile.hop.duration_s, clearance_m=profile.hop.clearance_m,
                   settle_s=profile.hop.settle_s, capacity_n=profile.grip.capacity_n,
                   physics_dt_s=1.0 / sim.physics_rate_hz, control_period_s=1.0 / sim.fsw_rate_hz,
                   substeps=substeps, fuel_budget_n_s=optimizer.fuel_budget_n_s,
                   time_limit_s=optimizer.time_limit_s)

    @property
    def steps_per_frame(self) -> int:
        return int(round(self.control_period_s / self.physics_dt_s))

    def substeps_for(self, robots: int) -> int:
        """Physics steps per native call for a team of `robots`: a divisor of the frame's steps."""
        top = max(1, min(self.substeps, ROBOT_SUBSTEPS_PER_CALL // robots))
        return max(k for k in range(1, top + 1) if self.steps_per_frame % k == 0)

    def dynamics(self, robots: int, batch: int) -> BatchDynamics:
        return BatchDynamics(robots, batch, self.physics_dt_s, self.substeps_for(robots))

    @property
    def climb_length_m(self) -> float:
        return float(np.hypot(self.goal[0] - self.start[0], self.goal[1] - self.start[1]))


@dataclass
class ClimbScores:
    """Per-configuration results of `evaluate_configurations`, arrays of one entry per configuration."""

    distance_m: np.ndarray          # f1: progress towards the goal
    theta_max_deg: np.ndarray       # f2
    theta_mean_deg: np.ndarray      # f3
    crossing_pair_s: np.ndarray     # constraint: tether-crossing pair seconds
    fuel_n_s: np.ndarray            # impulse spent
    sim_time_s: np.ndarray          # when the system stopped
    hops: np.ndarray                # hops completed
    reached_goal: np.ndarray        # the last round settled within budget and time

    @classmethod
    def empty(cls, count: int) -> ClimbScores:
        return cls(*(np.zeros(count) for _ in range(7)), np.zeros(count, dtype=bool))

    def take(self, index: np.ndarray, source: ClimbScores, source_index: np.ndarray) -> None:
        for name in self.__dataclass_fields__:
            getattr(self, name)[index] = getattr(source, name)[source_index]


def node_count(node_angle_deg: float) -> int:
    """m = 360 / alpha; alpha must divide 360."""
    m = 360.0 / node_angle_deg
    if abs(m - round(m)) > 1e-9:
        raise ValueError(f"node angle {node_angle_deg:g} deg does not divide 360")
    return int(round(m))


def genotype_angles(genotype: np.ndarray, node_angle_deg: float) -> list[float]:
    """The rim angles (degrees, ascending) of the set bits: robot i's tether node is the i-th."""
    return [float(j * node_angle_deg) for j in np.flatnonzero(np.asarray(genotype, dtype=bool))]


def padded_robots(count: int) -> int:
    return next(b for b in ROBOT_BUCKETS if b >= count)


def batch_chunks(count: int) -> list[int]:
    """Split `count` systems into batches of the fixed sizes (the last ones padded)."""
    small, large = BATCH_SIZES
    chunks = [large] * (count // large)
    rest = count % large
    if rest > 2 * small:
        chunks.append(large)  # one padded large call beats several small ones (Python cost per call)
    elif rest:
        chunks += [small] * math.ceil(rest / small)
    return chunks


def segments_cross(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Whether planar segments a0-a1 and b0-b1 properly intersect (arrays (..., 2)); touching ends do not."""
    def orientation(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    d1, d2 = orientation(b0, b1, a0), orientation(b0, b1, a1)
    d3, d4 = orientation(a0, a1, b0), orientation(a0, a1, b1)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def tether_pairs(robots: int) -> tuple[np.ndarray, np.ndarray]:
    first, second = np.triu_indices(robots, k=1)
    return first, second


def crossing_counts(node_xy: np.ndarray, robot_xy: np.ndarray, active: np.ndarray,
                    pairs: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Number of crossing tether pairs per system: nodes, robots (B x N x 2), active robots (B x N)."""
    first, second = pairs if pairs is not None else tether_pairs(node_xy.shape[1])
    if len(first) == 0:
        return np.zeros(len(node_xy), dtype=int)
    cross = segments_cross(node_xy[:, first], robot_xy[:, first], node_xy[:, second], robot_xy[:, second])
    return np.sum(cross & active[:, first] & active[:, second], axis=1)


def vartheta_deg(robot_xy: np.ndarray, payload_xy: np.ndarray, active: np.ndarray) -> np.ndarray:
    """vartheta (B): angle between -y and the line from the robots' centre of mass to the payload's CG."""
    weights = active.astype(float)
    centre = np.einsum("bn,bnk->bk", weights, robot_xy) / np.maximum(weights.sum(axis=1), 1.0)[:, None]
    line = payload_xy - centre
    return np.degrees(np.arctan2(np.abs(line[:, 0]), -line[:, 1]))


def _simulate_chunk(settings: FitnessSettings, configurations: list[list[float]], robots: int, batch: int
                    ) -> ClimbScores:
    """Climb `configurations` (rim angles, each at most `robots` long) together in one batch of `batch`."""
    c = settings.constants
    real = len(configurations)
    # Unused systems of a padded batch repeat the first configuration; their results are dropped.
    configurations = configurations + [configurations[0]] * (batch - real)
    counts = np.array([len(a) for a in configurations])
    active = np.arange(robots)[None, :] < counts[:, None]
    nodes = np.zeros((batch, robots, 2))
    offsets = np.zeros((batch, robots, 2))
    for b, angles in enumerate(configurations):
        body = node_positions_body(angles, settings.payload_radius_m)
        nodes[b, :len(angles)] = body
        stretches = equilibrium_stretches(body, c)
        offsets[b, :len(angles)] = formation_slots(np.zeros(2), body, c, stretches)
    gait = Gait(settings.start, settings.goal, settings.step_m, node_positions_body([90.0], 1.0), c)
    waypoints = gait.waypoints
    start = np.asarray(settings.start)
    heading = (np.asarray(settings.goal) - start) / max(settings.climb_length_m, 1e-12)

    d = settings.dynamics(robots, batch)
    calls_per_frame = settings.steps_per_frame // d.substeps
    robot_z, payload_z = -rest_penetration(c.robot_mass, c), -rest_penetration(c.payload_mass, c)
    r, v, R = d.view("r"), d.view("v"), d.view("R")
    phi, hold = d.view("phi"), d.view("hold")
    slots = start[None, None, :] + offsets
    slots[~active] = start
    r[:, :, :2], r[:, :, 2] = slots, robot_z
    R[:] = [start[0], start[1], payload_z]
    hold[:] = 1.0
    d.anchor[:] = slots
    d.nodes[:] = nodes
    d.capacity[:] = np.where(active, settings.capacity_n, PADDING_CAPACITY_N)
    d.constants[:] = c.as_vector()
    pad_b, pad_i = np.nonzero(~active)
    pairs = tether_pairs(robots)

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
            final_settle[wrapped[round_index[wrapped] > gait.rounds]] = True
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
            hop_to[go, :2] = waypoints[round_index[go]] + offsets[go, who]
            hop_to[go, 2] = robot_z
            phase[go], phase_start[go] = FLY, now

        flying = np.flatnonzero(phase == FLY)
        if len(flying):
            who = hopper[flying]
            s = np.clip((now - phase_start[flying]) / tau, 0.0, 1.0)[:, None]
            delta = hop_to[flying] - hop_from[flying]
            # Rest-to-rest minimum effort: cubic blend, acceleration linear in time.
            plan_r = hop_from[flying] + delta * (3 * s**2 - 2 * s**3)
            plan_v = delta * (6 * s - 6 * s**2) / tau
            plan_a = delta * (6 - 12 * s) / tau**2
            # Lift to the clearance and back: a quartic bump with zero rate at both ends.
            lift = settings.clearance_m * 16
            plan_r[:, 2:] += lift * s**2 * (1 - s) ** 2
            plan_v[:, 2:] += lift * (2 * s - 6 * s**2 + 4 * s**3) / tau
            plan_a[:, 2:] += lift * (2 - 12 * s + 12 * s**2) / tau**2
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
        crossing += np.where(running, crossing_counts(node_xy, robot_xy, active, pairs), 0) * dt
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


def _run_job(job: tuple[FitnessSettings, list[list[float]], int, int]) -> ClimbScores:
    return _simulate_chunk(*job)


class ConfigurationFitness:
    """Scores genotypes by their simulated climbs; many configurations per call, shared by workers."""

    def __init__(self, profile: Profile, workers: int | None = None):
        self.settings = FitnessSettings.from_profile(profile)
        self.node_angle_deg = profile.optimizer.node_angle_deg
        self.bits = node_count(self.node_angle_deg)
        self.max_robots = profile.optimizer.max_robots
        self.workers = max(1, min(workers if workers is not None else profile.optimizer.workers,
                                  os.cpu_count() or 1))
        self._pool: ProcessPoolExecutor | None = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> ConfigurationFitness:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def jobs(self, genotypes: np.ndarray) -> list[tuple[np.ndarray, tuple]]:
        """(indices, job) pairs: configurations grouped by padded robot count, cut into fixed batches."""
        counts = genotypes.sum(axis=1)
        jobs = []
        for bucket in sorted({padded_robots(int(n)) for n in counts if 1 <= n <= self.max_robots}):
            members = np.flatnonzero([1 <= n <= self.max_robots and padded_robots(int(n)) == bucket
                                      for n in counts])
            position = 0
            for size in batch_chunks(len(members)):
                index = members[position:position + size]
                position += len(index)
                angles = [genotype_angles(genotypes[i], self.node_angle_deg) for i in index]
                jobs.append((index, (self.settings, angles, bucket, size)))
        return jobs

    def evaluate(self, genotypes: np.ndarray) -> ClimbScores:
        """Scores of every genotype (P x m). Teams with no robot or above max_robots are not simulated:
        they score no distance and vartheta 180 deg (the constraints mark them infeasible)."""
        genotypes = np.asarray(genotypes, dtype=bool).reshape(-1, self.bits)
        scores = ClimbScores.empty(len(genotypes))
        scores.theta_max_deg[:] = 180.0
        scores.theta_mean_deg[:] = 180.0
        jobs = self.jobs(genotypes)
        # Largest jobs first so the workers finish together.
        jobs.sort(key=lambda job: -job[1][2] * job[1][3])
        # Compile (or load) every shape here first: workers then only load the cached native code,
        # and never build the same one twice at once.
        for robots, batch in sorted({(job[2], job[3]) for _, job in jobs}):
            self.settings.dynamics(robots, batch)
        if self.workers > 1 and len(jobs) > 1:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(self.workers)
            results = list(self._pool.map(_run_job, [job for _, job in jobs]))
        else:
            results = [_run_job(job) for _, job in jobs]
        for (index, _), result in zip(jobs, results, strict=True):
            scores.take(index, result, np.arange(len(index)))
        return scores
