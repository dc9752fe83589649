"""Fitness of team configurations (paper section VII, eq. 10) by simulating their climbs together.

A configuration is a genotype of m = 360 / alpha bits, bit j set when a robot is tethered to rim
node j (at angle j * alpha from the payload's x axis; robot order = node order). Its climb is
scored on what `simulate` runs, batched beside the rest of the population:

* the same physics: the kernel's step function (`craterhaul.model.build_step_function`, eq. 1-4 and
  8, velocity Verlet at the profile's physics rate), built by the same native cache
  (`craterhaul.native`); the controller's tether force is the kernel's eq. 2 (`tether_tension`);
* the same gait: one `fsw.gait.Gait` per configuration says whose turn it is (`is_turn`), where the
  hopper lands (`landing`) and when the climb is done (`finished`);
* a simplified controller (the flight software's eq. 9 hop NLP, estimator and grip sequence cost
  seconds a hop; 1,000 climbs must cost a minute). What it simplifies, exactly:
  1. the hop is the closed-form rest-to-rest path (`fitness_climb.hop_reference`: cubic blend in the
     plane, quartic lift to `hop.clearance_m`) over `hop.duration_s`, not the eq. 9 minimum-effort
     solution; thrust is the feed-forward m (a - f_g) - f_t(planned path) plus the flight software's
     PD gains, clipped to `robots.thrust_max_n`;
  2. the feedback acts on the plant's true state: no estimator, no sensor noise, no command delay,
     no fault injection;
  3. grips act at once: a release frees the spines and a landing engages them at the landing point
     (no `grip.actuation_time_s`, `grip.release_time_s`, holding thrust or 0.3 s thrust ramp of the
     flight software's GRIP_ATTEMPT), every grip catches with `grip.capacity_n` (no surface draw, no
     failed grip); a robot whose spines slip stays free until its turn;
  4. the next robot releases `hop.settle_s` after the last landing (the flight software waits the
     same settle, after its grip is confirmed).
  `tests/test_optimizer.py` bounds what this changes against `craterhaul.app.mission.run_mission`
  on the same configurations (docs/optimizer.md, "Fitness against simulate").

Each system stops when its fuel (the impulse integral of |T| dt over all its robots, N s: what a
cold-gas thruster's propellant mass is proportional to) reaches the budget, when its time limit
passes, or when the gait is finished and the last landing has settled. Objectives (eq. 10):
  f1 the payload's progress from R_0 towards the goal (projection on the unit start-goal vector,
     so sliding away scores negative, not as distance), metres, to maximise;
  f2, f3 the largest and the mean vartheta over the run, the angle between -y and the line from the
     robots' centre of mass to the payload's centre, degrees, to minimise;
constraint: tether-crossing time, the integral over the run of the number of crossing tether pairs
(each tether the straight segment from its rim node to its robot, projected on the plane), pair
seconds; a configuration is feasible when it is 0.

Systems are grouped by robot count, padded up to a few fixed counts and cut into batches of a fixed
size, so that only a handful of native shapes is ever compiled. Padding robots have their node at
the payload's centre and are kept on it (gripped at its position, tether slack), so they exert
nothing. The gait's events are applied here in Python; the frames between two events run in one
native call per batch (`craterhaul.app.fitness_climb`), which skips stopped systems.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import casadi as ca
import numpy as np

from craterhaul.app.fitness_climb import (
    ACCUMULATORS,
    MAX_FRAMES_PER_CALL,
    SETTING_NAMES,
    CarryLayout,
    NativeClimb,
    climb_function,
    climb_name,
)
from craterhaul.model import InputLayout, PhysicalConstants, StateLayout
from craterhaul.native import cache_directory
from craterhaul.profile import Profile
from craterhaul.statics import node_positions_body, rest_penetration
from fsw.controller import POSITION_GAIN_N_M, VELOCITY_GAIN_N_S_M
from fsw.gait import Gait

# Robot counts teams are padded up to, and the systems per batch: every count is one compiled shape.
ROBOT_BUCKETS = (1, 2, 3, 4, 5, 6, 7, 8, 10, 12, 14, 16, 20, 24, 32, 48, 64)
BATCH_SIZE = 4
# Native code size (and compile time) grows with robots x substeps: bigger teams unroll fewer physics
# steps in the step function that a control frame repeats.
ROBOT_SUBSTEPS_PER_CALL = 96
# Grip capacity of padding robots: they must never slip.
PADDING_CAPACITY_N = 1.0e9
# Build time per robot of a shape (code generation and gcc -O2, one core; measured on the 2-core machine of
# docs/optimizer.md, 89 robots' worth of shapes in 50 s on two): the compile notice's estimate.
COMPILE_S_PER_ROBOT = 1.0

SETTLE, FLY, DONE = 0, 1, 2
_A = {name: index for index, name in enumerate(ACCUMULATORS)}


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
    substeps: int                   # the most physics steps unrolled in the native step
    fuel_budget_n_s: float
    time_limit_s: float

    @classmethod
    def from_profile(cls, profile: Profile) -> FitnessSettings:
        sim, optimizer = profile.simulation, profile.optimizer
        ratio = int(round(sim.physics_rate_hz / sim.fsw_rate_hz))
        # The largest divisor of the frame's physics steps that fits in one unrolled step.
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
        """Physics steps unrolled per native step for a team of `robots`: a divisor of the frame's steps."""
        top = max(1, min(self.substeps, ROBOT_SUBSTEPS_PER_CALL // robots))
        return max(k for k in range(1, top + 1) if self.steps_per_frame % k == 0)

    @property
    def event_frames(self) -> tuple[int, int]:
        """Control frames from a release to the landing, and from a landing to the next release."""
        def frames_until(duration: float) -> int:
            count = 0
            while count * self.control_period_s < duration - 1e-9:
                count += 1
            return count

        return frames_until(self.hop_duration_s), frames_until(self.settle_s)

    @property
    def frames_per_call(self) -> int:
        """Control frames per native call: a divisor of both event spacings, so events fall between calls."""
        spacing = math.gcd(*self.event_frames) or 1
        return max(k for k in range(1, min(spacing, MAX_FRAMES_PER_CALL) + 1) if spacing % k == 0)

    @property
    def frame_limit(self) -> int:
        return int(math.ceil(self.time_limit_s / self.control_period_s))

    def climb_shape(self, robots: int, batch: int) -> tuple[int, int, float, int, int, int]:
        substeps = self.substeps_for(robots)
        return robots, batch, self.physics_dt_s, substeps, self.steps_per_frame // substeps, self.frames_per_call

    def climb_name(self, robots: int, batch: int) -> str:
        """The native climb's name: its shared objects in the disk cache start with it."""
        robots, batch, _, substeps, calls_per_frame, frames = self.climb_shape(robots, batch)
        return climb_name(robots, batch, substeps, calls_per_frame, frames)

    def function(self, robots: int, batch: int) -> ca.Function:
        """The native climb of this shape (built on first use, from the disk cache after)."""
        return climb_function(*self.climb_shape(robots, batch))

    def native_settings(self) -> list[float]:
        """The SETTING_NAMES row the native climb reads."""
        values = {"hop_duration": self.hop_duration_s, "clearance": self.clearance_m,
                  "thrust_max": self.thrust_max_n, "position_gain": POSITION_GAIN_N_M,
                  "velocity_gain": VELOCITY_GAIN_N_S_M, "fuel_budget": self.fuel_budget_n_s,
                  "frame_dt": self.control_period_s, "frame_limit": self.frame_limit,
                  "time_limit": self.time_limit_s}
        return [values[name] for name in SETTING_NAMES]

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
    """Split `count` systems into batches of BATCH_SIZE (the last one padded; padding systems never run)."""
    return [BATCH_SIZE] * math.ceil(count / BATCH_SIZE)


@dataclass
class TeamSetup:
    """A batch of configurations laid out for one climb: per system its robot count, which robot slots
    are real (`active`), the rim nodes p_i, its `Gait` (the flight software's), and the climb's start
    and heading. Unused systems of a padded batch repeat the first configuration; they never run."""

    counts: np.ndarray
    active: np.ndarray
    nodes: np.ndarray
    gaits: list[Gait]
    start: np.ndarray
    heading: np.ndarray

    @classmethod
    def of(cls, settings: FitnessSettings, configurations: list[list[float]], robots: int, batch: int
           ) -> TeamSetup:
        configurations = configurations + [configurations[0]] * (batch - len(configurations))
        counts = np.array([len(a) for a in configurations])
        nodes = np.zeros((batch, robots, 2))
        gaits = []
        for b, angles in enumerate(configurations):
            nodes[b, :len(angles)] = node_positions_body(angles, settings.payload_radius_m)
            gaits.append(Gait(settings.start, settings.goal, settings.step_m, nodes[b, :len(angles)],
                              settings.constants))
        start = np.asarray(settings.start)
        heading = (np.asarray(settings.goal) - start) / max(settings.climb_length_m, 1e-12)
        return cls(counts, np.arange(robots)[None, :] < counts[:, None], nodes, gaits, start, heading)

    def slots(self, round_index: int) -> np.ndarray:
        """Every robot's landing for round `round_index` (B x N x 2); padding robots at the start."""
        slots = np.tile(self.start, (*self.active.shape, 1))
        for b, gait in enumerate(self.gaits):
            slots[b, :gait.robots] = [gait.landing(i, round_index) for i in range(gait.robots)]
        return slots


class BatchClimb:
    """One batch of systems climbing together: the gait's events here, the frames between them native.

    Per control frame, in this order: padding robots are put back on the payload's centre; a gait
    event (landing, release, gait finished and settled) is applied to the systems it concerns; a
    flying robot gets its thrust (`fitness_climb`), its fuel is added, and a system whose fuel
    reached the budget stops; the physics advances the frame; then every running system samples
    vartheta and its crossing tether pairs.
    """

    def __init__(self, settings: FitnessSettings, configurations: list[list[float]], robots: int, batch: int,
                 function: ca.Function | None = None):
        self.settings, self.robots, self.batch, self.real = settings, robots, batch, len(configurations)
        self.team = TeamSetup.of(settings, configurations, robots, batch)
        self.native = NativeClimb(function if function is not None else settings.function(robots, batch),
                                  robots, batch)
        self.hops_done = np.zeros((batch, robots), dtype=int)   # per robot, what `Gait.is_turn` reads
        self.hopper = np.zeros(batch, dtype=int)
        self.reached = np.zeros(batch, dtype=bool)
        self._bind()
        self._place_team()

    def _bind(self) -> None:
        """Views of the native carry: state, inputs, accumulators."""
        robots, batch, carry = self.robots, self.batch, self.native.carry
        self.slices = sl = CarryLayout(robots).slices()
        xs, us = StateLayout(robots).slices(), InputLayout(robots).slices()
        x, u = carry[:, sl["x"]], carry[:, sl["u"]]
        self.acc = carry[:, sl["acc"]]
        self.r, self.R, self.hold = x[:, xs["r"]].reshape(batch, robots, 3), x[:, xs["R"]], x[:, xs["hold"]]
        self.anchor = u[:, us["anchor"]].reshape(batch, robots, 2)
        self.u, self.us = u, us

    def _place_team(self) -> None:
        """Every robot gripped at its formation slot around R_0 (as `initial_robot_positions`), at rest."""
        settings, team, carry, sl = self.settings, self.team, self.native.carry, self.slices
        c = settings.constants
        self.robot_z = -rest_penetration(c.robot_mass, c)
        slots = team.slots(0)
        self.r[:, :, :2], self.r[:, :, 2] = slots, self.robot_z
        self.R[:] = [team.start[0], team.start[1], -rest_penetration(c.payload_mass, c)]
        self.hold[:] = 1.0
        self.anchor[:] = slots
        self.u[:, self.us["nodes"]] = team.nodes.reshape(self.batch, -1)
        self.u[:, self.us["capacity"]] = np.where(team.active, settings.capacity_n, PADDING_CAPACITY_N)
        carry[:, sl["pad"]] = ~team.active
        carry[:, sl["active"]] = team.active
        carry[:, sl["c"]] = c.as_vector()
        carry[:, sl["settings"]] = settings.native_settings()
        self.acc[:, _A["stop_time"]] = settings.time_limit_s
        self.acc[:self.real, _A["running"]] = 1.0

    def running(self) -> np.ndarray:
        return np.flatnonzero(self.acc[:, _A["running"]] > 0)

    def stop(self, which: np.ndarray, now: float) -> None:
        self.acc[which, _A["running"]] = 0.0
        self.acc[which, _A["stop_time"]] = now
        self.acc[which, _A["final_x"]], self.acc[which, _A["final_y"]] = self.R[which, 0], self.R[which, 1]

    def land(self, systems: np.ndarray) -> None:
        """The hoppers of `systems` grip where they are."""
        who = self.hopper[systems]
        self.hold[systems, who] = 1.0
        self.anchor[systems, who] = self.r[systems, who, :2]
        self.hops_done[systems, who] += 1
        self.native.carry[:, self.slices["flying"]] = 0.0

    def release(self, systems: np.ndarray, frame: int) -> None:
        """Settled: a finished gait stops (goal reached), the others' next robot (`Gait.is_turn`) lets go
        and flies to its `Gait.landing`."""
        carry, sl = self.native.carry, self.slices
        for b in systems:
            gait, hops = self.team.gaits[b], self.hops_done[b, :self.team.counts[b]].tolist()
            if gait.finished(hops):
                self.reached[b] = True
                self.stop(np.array([b]), frame * self.settings.control_period_s)
                continue
            who = self.hopper[b] = next(i for i in range(gait.robots) if gait.is_turn(i, hops))
            self.hold[b, who] = 0.0
            carry[b, sl["hop_from"]] = self.r[b, who]
            carry[b, sl["hop_to"]] = [*gait.landing(who, hops[who] + 1), self.robot_z]
        carry[:, sl["hop_start"]] = frame
        carry[:, sl["hopper"]] = 0.0
        carry[np.arange(self.batch), sl["hopper"].start + self.hopper] = 1.0
        carry[:, sl["flying"]] = 1.0

    def run(self) -> ClimbScores:
        """Settle, fly, settle, ... until every system has stopped or the time limit."""
        settings = self.settings
        span = dict(zip((FLY, SETTLE), settings.event_frames, strict=True))
        frame, limit = 0, settings.frame_limit
        phase, phase_start = SETTLE, 0     # the team starts gripped: the first robot releases after a settle
        while True:
            running = self.running()
            if frame >= limit:
                self.stop(running, settings.time_limit_s)
                break
            if not len(running):
                break
            if frame - phase_start >= span[phase]:
                if phase == FLY:
                    self.land(running)
                else:
                    self.release(running, frame)
                phase, phase_start = SETTLE if phase == FLY else FLY, frame
                continue
            while frame < min(phase_start + span[phase], limit) and len(self.running()):
                self.native.advance()
                frame += settings.frames_per_call
        return self.scores()

    def scores(self) -> ClimbScores:
        acc = self.acc[:self.real]
        distance = (acc[:, [_A["final_x"], _A["final_y"]]] - self.team.start) @ self.team.heading
        return ClimbScores(distance_m=distance, theta_max_deg=acc[:, _A["theta_max"]].copy(),
                           theta_mean_deg=acc[:, _A["theta_sum"]] / np.maximum(acc[:, _A["samples"]], 1),
                           crossing_pair_s=acc[:, _A["crossing"]].copy(), fuel_n_s=acc[:, _A["fuel"]].copy(),
                           sim_time_s=acc[:, _A["stop_time"]].copy(),
                           hops=self.hops_done[:self.real].sum(axis=1).astype(float),
                           reached_goal=self.reached[:self.real].copy())


def simulate_batch(settings: FitnessSettings, configurations: list[list[float]], robots: int, batch: int,
                   function: ca.Function | None = None) -> ClimbScores:
    """Climb `configurations` (rim angles, each at most `robots` long) together in one batch of `batch`."""
    return BatchClimb(settings, configurations, robots, batch, function).run()


def _prepare(job: tuple[FitnessSettings, int, int]) -> ca.Function:
    settings, robots, batch = job
    return settings.function(robots, batch)


def _run_job(job: tuple[FitnessSettings, list[list[float]], int, int, ca.Function]) -> ClimbScores:
    return simulate_batch(*job)


class ConfigurationFitness:
    """Scores genotypes by their simulated climbs; many configurations per call, shared by workers.

    `notice(text)` hears about long waits (the first run's native compiles)."""

    def __init__(self, profile: Profile, workers: int | None = None, notice: Callable[[str], None] | None = None):
        self.settings = FitnessSettings.from_profile(profile)
        self.node_angle_deg = profile.optimizer.node_angle_deg
        self.bits = node_count(self.node_angle_deg)
        self.max_robots = profile.optimizer.max_robots
        self.workers = max(1, min(workers if workers is not None else profile.optimizer.workers,
                                  os.cpu_count() or 1))
        self.notice = notice
        self._pool: ProcessPoolExecutor | None = None
        self._functions: dict[tuple[int, int], ca.Function] = {}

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

    def prepare(self, shapes: list[tuple[int, int]]) -> None:
        """Build (or load from the disk cache) the native climb of every new (robots, batch) shape, largest
        first, shared over the workers. Shapes the disk cache has never held are compiled: `notice` hears
        which and about how long before, and when it is done."""
        shapes = sorted(set(shapes) - set(self._functions), key=lambda shape: -shape[0])
        if not shapes:
            return
        cache = cache_directory()
        cold = [shape for shape in shapes if not any(cache.glob(f"{self.settings.climb_name(*shape)}_*.so"))]
        began = time.perf_counter()
        if cold and self.notice is not None:
            estimate = sum(robots for robots, _ in cold) * COMPILE_S_PER_ROBOT / self.workers
            self.notice(f"compiling the fitness climb for team sizes {', '.join(str(r) for r, _ in cold)} "
                        f"(first run only, ~{max(estimate, 1.0):.0f} s)...")
        # A native climb pickles as the path of its shared object: built in a worker, loaded here.
        arguments = [(self.settings, *shape) for shape in shapes]
        functions = (self._worker_pool().map(_prepare, arguments) if self.workers > 1 and len(shapes) > 1
                     else map(_prepare, arguments))
        self._functions.update(zip(shapes, functions, strict=True))
        if cold and self.notice is not None:
            self.notice(f"fitness climb compiled in {time.perf_counter() - began:.0f} s")

    def _worker_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers)
        return self._pool

    def evaluate(self, genotypes: np.ndarray) -> ClimbScores:
        """Scores of every genotype (P x m). Teams with no robot or above max_robots are not simulated:
        they score no distance and vartheta 180 deg (the constraints mark them infeasible)."""
        genotypes = np.asarray(genotypes, dtype=bool).reshape(-1, self.bits)
        scores = ClimbScores.empty(len(genotypes))
        scores.theta_max_deg[:] = 180.0
        scores.theta_mean_deg[:] = 180.0
        # Largest jobs first (robots x systems) so the workers finish together.
        jobs = sorted(self.jobs(genotypes), key=lambda job: -job[1][2] * len(job[1][1]))
        self.prepare([job[2:4] for _, job in jobs])
        # A native climb pickles as the path of its shared object: the workers only load it.
        jobs = [(index, (*job, self._functions[job[2:4]])) for index, job in jobs]
        if self.workers > 1 and len(jobs) > 1:
            results = list(self._worker_pool().map(_run_job, [job for _, job in jobs]))
        else:
            results = [_run_job(job) for _, job in jobs]
        for (index, _), result in zip(jobs, results, strict=True):
            scores.take(index, result, np.arange(len(index)))
        return scores
