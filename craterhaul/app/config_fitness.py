"""Fitness of team configurations (paper section VII, eq. 10) by simulating their climbs together.

A configuration is a genotype of m = 360 / alpha bits, bit j set when a robot is tethered to rim
node j (at angle j * alpha from the payload's x axis; robot order = node order). Its climb runs on
the plant's own step function (`craterhaul.model.build_step_function`, eq. 1-4 and 8, compiled) beside
other configurations of the population, with a simplified version of the flight software's gait:

* one robot hops at a time, in node order, round after round; in round k every robot lands at its
  formation slot for waypoint R_k (`fsw.gait.Gait` waypoints, `craterhaul.statics.formation_slots`);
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

Systems are grouped by robot count, padded up to a few fixed counts and cut into batches of a fixed
size, so that only a handful of native shapes is ever compiled. Padding robots have their node at
the payload's centre and are kept on it (gripped at its position, tether slack), so they exert
nothing. The gait's events are applied in Python; the frames between two events (controller,
physics, samples) run in one native call per batch (`climb_function`), which skips stopped systems.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from craterhaul.model import CONSTANT_NAMES, InputLayout, PhysicalConstants, StateLayout, build_step_function
from craterhaul.native import shared_library
from craterhaul.profile import Profile
from craterhaul.statics import equilibrium_stretches, formation_slots, node_positions_body, rest_penetration
from fsw.flight_software import POSITION_GAIN_N_M, VELOCITY_GAIN_N_S_M
from fsw.gait import Gait

# Robot counts teams are padded up to, and the systems per batch: every count is one compiled shape.
ROBOT_BUCKETS = (1, 2, 3, 4, 5, 6, 7, 8, 10, 12, 14, 16, 20, 24, 32, 48, 64)
BATCH_SIZE = 4
# Native code size (and compile time) grows with robots x substeps: bigger teams unroll fewer physics
# steps in the step function that a control frame repeats.
ROBOT_SUBSTEPS_PER_CALL = 96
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

    def climb_shape(self, robots: int, batch: int) -> tuple[int, int, float, int, int, int]:
        substeps = self.substeps_for(robots)
        return robots, batch, self.physics_dt_s, substeps, self.steps_per_frame // substeps, self.frames_per_call

    def library(self, robots: int, batch: int) -> str | None:
        """Build (or find) the native climb for this shape; its path, for workers to load."""
        return climb_library(*self.climb_shape(robots, batch))

    def climb(self, robots: int, batch: int, library: str | None = None) -> NativeClimb:
        return NativeClimb(climb_function(*self.climb_shape(robots, batch), library=library), robots, batch)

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


# ---------------------------------------------------------------------------------------------
# The climb between gait events as native code.
#
# Every system of a batch hops on the same clock (settle, fly, settle, ...), so the gait's events
# (a landing, a release, the last round settling) fall on the same control frames for all of them.
# Between two events nothing in the gait changes but the hopper's thrust, which is a closed-form
# function of time and of the plant's true state. So the frames between events run in one native
# call: per frame the hop controller, the physics steps, and the vartheta and tether-crossing
# samples, exactly as the per-frame loop did in Python. A system that has stopped is skipped.

# Layout of the per-system accumulators carried from frame to frame.
ACCUMULATORS = ("fuel", "theta_sum", "theta_max", "samples", "crossing", "running", "final_x", "final_y",
                "stop_time", "frame")
_A = {name: index for index, name in enumerate(ACCUMULATORS)}
# Settings the native code reads at run time (so one compiled shape serves every profile).
SETTING_NAMES = ("hop_duration", "clearance", "thrust_max", "position_gain", "velocity_gain", "fuel_budget",
                 "frame_dt", "frame_limit", "time_limit")
_S = {name: index for index, name in enumerate(SETTING_NAMES)}
# Most control frames per native call (the gait's event spacing is cut into chunks of this or less).
MAX_FRAMES_PER_CALL = 25


@dataclass(frozen=True)
class CarryLayout:
    """One system's column of the native climb: state, inputs, accumulators, gait parameters, constants."""

    robots: int

    def sizes(self) -> dict[str, int]:
        n = self.robots
        return {"x": StateLayout(n).size, "u": InputLayout(n).size, "acc": len(ACCUMULATORS),
                "hopper": n, "pad": n, "active": n, "flying": 1, "hop_from": 3, "hop_to": 3, "hop_start": 1,
                "settings": len(SETTING_NAMES), "c": len(CONSTANT_NAMES)}

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, size in self.sizes().items():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def size(self) -> int:
        return sum(self.sizes().values())


def _frame_functions(robots: int) -> tuple[ca.Function, ca.Function]:
    """(before, after) the physics of one control frame, for one system, as SX functions of the carry."""
    n = robots
    layout = CarryLayout(n)
    sl = layout.slices()
    xs, us = StateLayout(n).slices(), InputLayout(n).slices()
    carry = ca.SX.sym("carry", layout.size)
    x, u, acc = carry[sl["x"]], carry[sl["u"]], carry[sl["acc"]]
    hopper, pad, active = carry[sl["hopper"]], carry[sl["pad"]], carry[sl["active"]]
    flying, hop_from, hop_to, hop_start = carry[sl["flying"]], carry[sl["hop_from"]], carry[sl["hop_to"]], \
        carry[sl["hop_start"]]
    st, cv = carry[sl["settings"]], carry[sl["c"]]
    c = dict(zip(CONSTANT_NAMES, ca.vertsplit(cv), strict=True))
    gravity = ca.vertcat(0, -c["gravity"] * ca.sin(c["slope"]), -c["gravity"] * ca.cos(c["slope"]))
    tau, dt = st[_S["hop_duration"]], st[_S["frame_dt"]]
    r = ca.reshape(x[xs["r"]], 3, n)
    v = ca.reshape(x[xs["v"]], 3, n)
    R, phi = x[xs["R"]], x[xs["phi"]]
    nodes = ca.reshape(u[us["nodes"]], 2, n)
    frame, running = acc[_A["frame"]], acc[_A["running"]]
    now = frame * dt
    stop_time, final_x, final_y, fuel = (acc[_A[k]] for k in ("stop_time", "final_x", "final_y", "fuel"))

    # The time limit: the per-frame loop ran frames 0 .. frame_limit - 1.
    limit = running * (frame >= st[_S["frame_limit"]])
    stop_time = ca.if_else(limit, st[_S["time_limit"]], stop_time)
    final_x, final_y = ca.if_else(limit, R[0], final_x), ca.if_else(limit, R[1], final_y)
    running = running - limit

    # Padding robots ride on the payload's centre so their slack tethers never pull.
    keep = 1 - pad
    r_new = ca.vertcat(keep.T * r[0, :] + pad.T * R[0], keep.T * r[1, :] + pad.T * R[1], r[2, :])
    v_new = v * ca.repmat(keep.T, 3, 1)
    anchor = ca.reshape(u[us["anchor"]], 2, n)
    anchor_new = ca.vertcat(keep.T * anchor[0, :] + pad.T * R[0], keep.T * anchor[1, :] + pad.T * R[1])

    # The hopper's thrust (see `_simulate_chunk`'s docstring for the law).
    own_r, own_v = ca.mtimes(r_new, hopper), ca.mtimes(v_new, hopper)
    s = ca.fmin(ca.fmax((now - hop_start * dt) / tau, 0.0), 1.0)
    delta = hop_to - hop_from
    plan_r = hop_from + delta * (3 * s**2 - 2 * s**3)
    plan_v = delta * (6 * s - 6 * s**2) / tau
    plan_a = delta * (6 - 12 * s) / tau**2
    lift = st[_S["clearance"]] * 16
    plan_r[2] += lift * s**2 * (1 - s) ** 2
    plan_v[2] += lift * (2 * s - 6 * s**2 + 4 * s**3) / tau
    plan_a[2] += lift * (2 - 12 * s + 12 * s**2) / tau**2
    node = ca.mtimes(nodes, hopper)
    cos, sin = ca.cos(phi), ca.sin(phi)
    node_r = ca.vertcat(R[0] + cos * node[0] - sin * node[1], R[1] + sin * node[0] + cos * node[1], R[2])
    line = node_r - plan_r
    length = ca.fmax(ca.norm_2(line), 1e-9)
    rate = -ca.dot(line, plan_v) / length
    stretch = length - c["tether_rest_length"]
    tension = ca.if_else(stretch > 0, ca.fmax(0.0, c["tether_stiffness"] * stretch + c["tether_damping"] * rate),
                         0.0)
    tether = tension * line / length
    thrust = (c["robot_mass"] * (plan_a - gravity) - tether + st[_S["position_gain"]] * (plan_r - own_r)
              + st[_S["velocity_gain"]] * (plan_v - own_v))
    magnitude = ca.norm_2(thrust)
    scale = ca.fmin(1.0, st[_S["thrust_max"]] / ca.fmax(magnitude, 1e-12))
    on = flying * running
    fuel = fuel + on * magnitude * scale * dt
    spent = on * (fuel >= st[_S["fuel_budget"]])
    stop_time = ca.if_else(spent, now + dt, stop_time)
    final_x, final_y = ca.if_else(spent, R[0], final_x), ca.if_else(spent, R[1], final_y)
    running = running - spent
    thrust_all = ca.mtimes(thrust * scale * (on - spent), hopper.T)

    x_out = ca.vertcat(ca.vec(r_new), ca.vec(v_new), x[6 * n:])
    u_out = ca.vertcat(ca.vec(thrust_all), ca.vec(anchor_new), u[5 * n:])
    acc_out = ca.vertcat(*[{"fuel": fuel, "running": running, "final_x": final_x, "final_y": final_y,
                             "stop_time": stop_time}.get(name, acc[_A[name]]) for name in ACCUMULATORS])
    before = ca.Function(f"fit_before_n{n}", [carry], [ca.vertcat(x_out, u_out, acc_out, carry[sl["hopper"].start:])],
                         {"cse": True})

    # After the physics: sample vartheta and the crossing tethers of a running system.
    weights = active
    centre_x = ca.dot(weights, r[0, :].T) / ca.fmax(ca.sum1(weights), 1.0)
    centre_y = ca.dot(weights, r[1, :].T) / ca.fmax(ca.sum1(weights), 1.0)
    theta = ca.atan2(ca.fabs(R[0] - centre_x), -(R[1] - centre_y)) * (180.0 / np.pi)
    node_x = R[0] + cos * nodes[0, :] - sin * nodes[1, :]
    node_y = R[1] + sin * nodes[0, :] + cos * nodes[1, :]
    count = 0
    for i, j in zip(*tether_pairs(n), strict=True):
        a0, a1 = (node_x[i], node_y[i]), (r[0, i], r[1, i])
        b0, b1 = (node_x[j], node_y[j]), (r[0, j], r[1, j])

        def orientation(p, q, w):
            return (q[0] - p[0]) * (w[1] - p[1]) - (q[1] - p[1]) * (w[0] - p[0])

        d1, d2 = orientation(b0, b1, a0), orientation(b0, b1, a1)
        d3, d4 = orientation(a0, a1, b0), orientation(a0, a1, b1)
        count += active[i] * active[j] * ((d1 * d2) < 0) * ((d3 * d4) < 0)
    running = acc[_A["running"]]
    theta_max = acc[_A["theta_max"]]
    updates = {"theta_sum": acc[_A["theta_sum"]] + running * theta, "samples": acc[_A["samples"]] + running,
               "theta_max": ca.if_else(running, ca.fmax(theta_max, theta), theta_max),
               "crossing": acc[_A["crossing"]] + running * count * dt, "frame": frame + 1}
    acc_after = ca.vertcat(*[updates.get(name, acc[_A[name]]) for name in ACCUMULATORS])
    after = ca.Function(f"fit_after_n{n}", [carry],
                        [ca.vertcat(carry[:sl["acc"].start], acc_after, carry[sl["hopper"].start:])], {"cse": True})
    return before, after


@lru_cache(maxsize=64)
def climb_expression(robots: int, batch: int, dt: float, substeps: int, calls_per_frame: int, frames: int
                     ) -> ca.Function:
    """The function (before compilation) advancing `batch` carries (CarryLayout columns) by `frames` control frames."""
    layout = CarryLayout(robots)
    sl = layout.slices()
    before, after = _frame_functions(robots)
    single = build_step_function(robots, dt, substeps, "verlet")
    step = ca.Function(f"fit_step_n{robots}_k{substeps}", single.sx_in(), single.call(single.sx_in())[:1],
                       {"cse": True})
    carry = ca.MX.sym("carry", layout.size)
    state = before(carry)
    x, u, c = state[sl["x"]], state[sl["u"]], state[sl["c"]]
    for _ in range(calls_per_frame):
        x = step(x, u, c)
    frame = ca.Function("fit_frame", [carry], [after(ca.vertcat(x, state[sl["x"].stop:]))])
    chunk = frame.fold(frames)
    skip = ca.Function("fit_skip", [carry], [carry])
    # A stopped system is not stepped: the switch evaluates only the branch it takes.
    switch = ca.Function.conditional("fit_switch", [skip], chunk)
    inner = ca.MX.sym("carry", layout.size)
    one = ca.Function("fit_one", [inner], [switch(inner[sl["acc"].start + _A["running"]], inner)])
    mapped = one.map(batch)
    arguments = mapped.mx_in()
    return ca.Function(_climb_name(robots, batch, substeps, calls_per_frame, frames), arguments,
                       mapped.call(arguments))


def _climb_name(robots: int, batch: int, substeps: int, calls_per_frame: int, frames: int) -> str:
    return f"fit_n{robots}_k{substeps}x{calls_per_frame}_f{frames}_b{batch}"


@lru_cache(maxsize=64)
def climb_library(robots: int, batch: int, dt: float, substeps: int, calls_per_frame: int, frames: int
                  ) -> str | None:
    """The shared object of `climb_expression` (built once per machine, see `craterhaul.native`), or None."""
    function = climb_expression(robots, batch, dt, substeps, calls_per_frame, frames)

    def write(path) -> None:
        generator = ca.CodeGenerator(path.name, {"with_header": False})
        generator.add(function)
        generator.generate(str(path.parent) + os.sep)

    library = shared_library(function.name(), write)
    return None if library is None else str(library)


_loaded: dict[str, ca.Function] = {}


def climb_function(robots: int, batch: int, dt: float, substeps: int, calls_per_frame: int, frames: int,
                   library: str | None = None) -> ca.Function:
    """The native climb; `library` (from `climb_library` in the parent) spares a worker the code generation."""
    if library is None:
        library = climb_library(robots, batch, dt, substeps, calls_per_frame, frames)
    if library is None:  # no C compiler: CasADi's virtual machine, same results
        return climb_expression(robots, batch, dt, substeps, calls_per_frame, frames)
    if library not in _loaded:
        _loaded[library] = ca.external(_climb_name(robots, batch, substeps, calls_per_frame, frames), library)
    return _loaded[library]

class NativeClimb:
    """`climb_function` bound to a (batch x CarryLayout) array: `carry` is read and written in place."""

    def __init__(self, function: ca.Function, robots: int, batch: int):
        self.carry = np.zeros((batch, CarryLayout(robots).size))
        self._next = np.zeros_like(self.carry)
        self._buffer, self._trigger = function.buffer()
        # (B x n) C-order arrays are (n x B) column-major buffers: what CasADi expects.
        self._buffer.set_arg(0, memoryview(self.carry.reshape(-1)))
        self._buffer.set_res(0, memoryview(self._next.reshape(-1)))

    def advance(self) -> None:
        self._trigger()
        self.carry[...] = self._next


@dataclass
class TeamSetup:
    """A batch of configurations laid out for one climb: per system its robot count, which robot slots
    are real (`active`), the rim nodes p_i, each robot's formation offset from the payload, and the
    gait's waypoints with the climb's start and heading. Unused systems of a padded batch repeat the
    first configuration; they never run."""

    counts: np.ndarray
    active: np.ndarray
    nodes: np.ndarray
    offsets: np.ndarray
    waypoints: np.ndarray
    start: np.ndarray
    heading: np.ndarray

    @property
    def rounds(self) -> int:
        """The gait's rounds: round k draws the payload to waypoints[k]."""
        return len(self.waypoints) - 1

    @classmethod
    def of(cls, settings: FitnessSettings, configurations: list[list[float]], robots: int, batch: int
           ) -> TeamSetup:
        c = settings.constants
        configurations = configurations + [configurations[0]] * (batch - len(configurations))
        counts = np.array([len(a) for a in configurations])
        nodes = np.zeros((batch, robots, 2))
        offsets = np.zeros((batch, robots, 2))
        for b, angles in enumerate(configurations):
            body = node_positions_body(angles, settings.payload_radius_m)
            nodes[b, :len(angles)] = body
            offsets[b, :len(angles)] = formation_slots(np.zeros(2), body, c, equilibrium_stretches(body, c))
        gait = Gait(settings.start, settings.goal, settings.step_m, node_positions_body([90.0], 1.0), c)
        start = np.asarray(settings.start)
        heading = (np.asarray(settings.goal) - start) / max(settings.climb_length_m, 1e-12)
        return cls(counts, np.arange(robots)[None, :] < counts[:, None], nodes, offsets, gait.waypoints, start,
                   heading)


def _simulate_chunk(settings: FitnessSettings, configurations: list[list[float]], robots: int, batch: int,
                    library: str | None = None) -> ClimbScores:
    """Climb `configurations` (rim angles, each at most `robots` long) together in one batch of `batch`.

    Per control frame, in this order: padding robots are put back on the payload's centre; a gait
    event (landing, release, last round settled) is applied to the systems it concerns; a flying
    robot gets its thrust (the closed-form plan, feed-forward and PD on the true state, clipped),
    its fuel is added, and a system whose fuel reached the budget stops; the physics advances the
    frame; then every running system samples vartheta and its crossing tether pairs. The gait's
    events are applied here, everything between two events runs in `climb_function`'s native code.
    """
    c = settings.constants
    real = len(configurations)
    team = TeamSetup.of(settings, configurations, robots, batch)
    counts, active, nodes, offsets = team.counts, team.active, team.nodes, team.offsets
    waypoints, start, heading = team.waypoints, team.start, team.heading

    layout = CarryLayout(robots)
    sl = layout.slices()
    xs, us = StateLayout(robots).slices(), InputLayout(robots).slices()
    climb = settings.climb(robots, batch, library)
    carry = climb.carry
    x, u, acc = carry[:, sl["x"]], carry[:, sl["u"]], carry[:, sl["acc"]]
    r = x[:, xs["r"]].reshape(batch, robots, 3)
    R = x[:, xs["R"]]
    hold = x[:, xs["hold"]]
    anchor = u[:, us["anchor"]].reshape(batch, robots, 2)
    robot_z, payload_z = -rest_penetration(c.robot_mass, c), -rest_penetration(c.payload_mass, c)
    slots = start[None, None, :] + offsets
    slots[~active] = start
    r[:, :, :2], r[:, :, 2] = slots, robot_z
    R[:] = [start[0], start[1], payload_z]
    hold[:] = 1.0
    anchor[:] = slots
    u[:, us["nodes"]] = nodes.reshape(batch, -1)
    u[:, us["capacity"]] = np.where(active, settings.capacity_n, PADDING_CAPACITY_N)
    carry[:, sl["pad"]] = ~active
    carry[:, sl["active"]] = active
    carry[:, sl["c"]] = c.as_vector()
    frame_limit = int(math.ceil(settings.time_limit_s / settings.control_period_s))
    carry[:, sl["settings"]] = [{"hop_duration": settings.hop_duration_s, "clearance": settings.clearance_m,
                                 "thrust_max": settings.thrust_max_n, "position_gain": POSITION_GAIN_N_M,
                                 "velocity_gain": VELOCITY_GAIN_N_S_M, "fuel_budget": settings.fuel_budget_n_s,
                                 "frame_dt": settings.control_period_s, "frame_limit": frame_limit,
                                 "time_limit": settings.time_limit_s}[name] for name in SETTING_NAMES]
    acc[:, _A["stop_time"]] = settings.time_limit_s
    acc[:real, _A["running"]] = 1.0

    dt = settings.control_period_s
    fly_frames, settle_frames = settings.event_frames
    chunk = settings.frames_per_call

    hopper = np.zeros(batch, dtype=int)
    round_index = np.ones(batch, dtype=int)
    final_settle = np.zeros(batch, dtype=bool)
    hops = np.zeros(batch, dtype=int)
    reached = np.zeros(batch, dtype=bool)
    systems = np.arange(batch)
    phase, phase_start, frame = SETTLE, 0, 0

    def stop(which: np.ndarray, now: float) -> None:
        acc[which, _A["running"]] = 0.0
        acc[which, _A["stop_time"]] = now
        acc[which, _A["final_x"]], acc[which, _A["final_y"]] = R[which, 0], R[which, 1]

    while True:
        running = np.flatnonzero(acc[:, _A["running"]] > 0)
        if frame >= frame_limit:
            stop(running, settings.time_limit_s)
            break
        if not len(running):
            break
        now = frame * dt
        if phase == FLY and frame - phase_start >= fly_frames:
            who = hopper[running]
            hold[running, who] = 1.0
            anchor[running, who] = r[running, who, :2]
            hops[running] += 1
            hopper[running] += 1
            wrapped = running[hopper[running] >= counts[running]]
            hopper[wrapped] = 0
            round_index[wrapped] += 1
            final_settle[wrapped[round_index[wrapped] > team.rounds]] = True
            phase, phase_start = SETTLE, frame
            carry[:, sl["flying"]] = 0.0
        if phase == SETTLE and frame - phase_start >= settle_frames:
            finished = running[final_settle[running]]
            reached[finished] = True
            stop(finished, now)
            go = running[~final_settle[running]]
            who = hopper[go]
            hold[go, who] = 0.0
            carry[go, sl["hop_from"]] = r[go, who]
            carry[go, sl["hop_to"].start:sl["hop_to"].start + 2] = waypoints[round_index[go]] + offsets[go, who]
            carry[go, sl["hop_to"].start + 2] = robot_z
            carry[:, sl["hop_start"]] = frame
            carry[:, sl["hopper"]] = 0.0
            carry[systems, sl["hopper"].start + hopper] = 1.0
            carry[:, sl["flying"]] = 1.0
            phase, phase_start = FLY, frame
            if not len(go):
                continue
        upto = phase_start + (fly_frames if phase == FLY else settle_frames)
        while frame < upto and frame < frame_limit:
            climb.advance()
            frame += chunk
            if not np.any(acc[:, _A["running"]] > 0):
                break

    final_xy = acc[:, [_A["final_x"], _A["final_y"]]]
    distance = (final_xy - start) @ heading
    scores = ClimbScores(distance_m=distance, theta_max_deg=acc[:, _A["theta_max"]].copy(),
                         theta_mean_deg=acc[:, _A["theta_sum"]] / np.maximum(acc[:, _A["samples"]], 1),
                         crossing_pair_s=acc[:, _A["crossing"]].copy(), fuel_n_s=acc[:, _A["fuel"]].copy(),
                         sim_time_s=acc[:, _A["stop_time"]].copy(), hops=hops.astype(float), reached_goal=reached)
    keep = np.arange(real)
    result = ClimbScores.empty(real)
    result.take(keep, scores, keep)
    return result


def _prepare(job: tuple[FitnessSettings, int, int]) -> str | None:
    settings, robots, batch = job
    return settings.library(robots, batch)


def _run_job(job: tuple[FitnessSettings, list[list[float]], int, int, str | None]) -> ClimbScores:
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
        self._libraries: dict[tuple[int, int], str | None] = {}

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
        # Largest jobs first (robots x systems) so the workers finish together.
        jobs = sorted(self.jobs(genotypes), key=lambda job: -job[1][2] * len(job[1][1]))
        if self.workers > 1 and self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers)
        # Build (or find in the disk cache) every new shape first, each once, largest first and shared
        # over the workers; the climbs then only load the shared objects.
        shapes = sorted({job[2:4] for _, job in jobs} - set(self._libraries), key=lambda shape: -shape[0])
        if shapes:
            arguments = [(self.settings, *shape) for shape in shapes]
            paths = (self._pool.map(_prepare, arguments) if self._pool is not None and len(shapes) > 1
                     else map(_prepare, arguments))
            self._libraries.update(zip(shapes, paths, strict=True))
        jobs = [(index, (*job, self._libraries[job[2:4]])) for index, job in jobs]
        if self._pool is not None and len(jobs) > 1:
            results = list(self._pool.map(_run_job, [job for _, job in jobs]))
        else:
            results = [_run_job(job) for _, job in jobs]
        for (index, _), result in zip(jobs, results, strict=True):
            scores.take(index, result, np.arange(len(index)))
        return scores
