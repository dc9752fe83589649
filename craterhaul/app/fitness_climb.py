"""The fitness climb between two gait events, as one native call per batch (see `config_fitness`).

Every system of a batch hops on the same clock (settle, fly, settle, ...), so the gait's events (a
landing, a release, the last round settling) fall on the same control frames for all of them and
are applied in Python. Between two events nothing in the gait changes but the hopper's thrust, a
closed-form function of time and of the plant's true state, so those frames run natively: per
frame the hop controller, the kernel's step function (`craterhaul.model.build_step_function`, the
one `simulate`'s plant runs), then the vartheta and tether-crossing samples. The controller's force
laws are the kernel's too (`tether_tension`, eq. 2; `gravity_vector`; `rotate`); the code is built
and cached by `craterhaul.native.compile_function`, like the plant's. A stopped system is skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from craterhaul.model import (
    CONSTANT_NAMES,
    InputLayout,
    StateLayout,
    build_step_function,
    gravity_vector,
    rotate,
    tether_tension,
)
from craterhaul.native import compile_function

# Per-system accumulators carried from frame to frame.
ACCUMULATORS = ("fuel", "theta_sum", "theta_max", "samples", "crossing", "running", "final_x", "final_y",
                "stop_time", "frame")
# Settings the native code reads at run time (so one compiled shape serves every profile).
SETTING_NAMES = ("hop_duration", "clearance", "thrust_max", "position_gain", "velocity_gain", "fuel_budget",
                 "frame_dt", "frame_limit", "time_limit")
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


def hop_reference(s, start, target, duration, clearance):
    """The closed-form hop at phase s = t / tau in [0, 1]: (position, velocity, acceleration), 3-vectors.

    In the plane the rest-to-rest minimum-effort path of a free mass (the cubic blend 3 s^2 - 2 s^3:
    acceleration linear in time); along z a quartic lift 16 h s^2 (1 - s)^2 to the clearance h, zero
    rate at both ends. Works on numbers and on CasADi expressions.
    """
    delta = target - start
    lift = 16 * clearance
    position = start + delta * (3 * s**2 - 2 * s**3)
    velocity = delta * (6 * s - 6 * s**2) / duration
    acceleration = delta * (6 - 12 * s) / duration**2
    position[2] += lift * s**2 * (1 - s) ** 2
    velocity[2] += lift * (2 * s - 6 * s**2 + 4 * s**3) / duration
    acceleration[2] += lift * (2 - 12 * s + 12 * s**2) / duration**2
    return position, velocity, acceleration


def segments_cross(a0, a1, b0, b1):
    """Whether planar segments a0-a1 and b0-b1 properly intersect (touching ends do not); points are
    (x, y) pairs of numbers, arrays or CasADi expressions. 1/True when they cross."""
    def orientation(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    d1, d2 = orientation(b0, b1, a0), orientation(b0, b1, a1)
    d3, d4 = orientation(a0, a1, b0), orientation(a0, a1, b1)
    return (d1 * d2 < 0) * (d3 * d4 < 0)


class _Carry:
    """The symbolic parts of one system's carry, named (see `CarryLayout`)."""

    def __init__(self, robots: int):
        n = self.robots = robots
        self.layout = CarryLayout(n)
        self.slices = sl = self.layout.slices()
        xs, us = StateLayout(n).slices(), InputLayout(n).slices()
        self.symbol = carry = ca.SX.sym("carry", self.layout.size)
        self.x, self.u, acc = carry[sl["x"]], carry[sl["u"]], carry[sl["acc"]]
        self.acc = dict(zip(ACCUMULATORS, ca.vertsplit(acc), strict=True))
        self.settings = dict(zip(SETTING_NAMES, ca.vertsplit(carry[sl["settings"]]), strict=True))
        self.c = dict(zip(CONSTANT_NAMES, ca.vertsplit(carry[sl["c"]]), strict=True))
        for name in ("hopper", "pad", "active", "flying", "hop_from", "hop_to", "hop_start"):
            setattr(self, name, carry[sl[name]])
        self.r, self.v = ca.reshape(self.x[xs["r"]], 3, n), ca.reshape(self.x[xs["v"]], 3, n)
        self.R, self.phi = self.x[xs["R"]], self.x[xs["phi"]]
        self.nodes = ca.reshape(self.u[us["nodes"]], 2, n)
        self.anchor = ca.reshape(self.u[us["anchor"]], 2, n)

    def with_accumulators(self, updates: dict, x=None, u=None) -> ca.SX:
        """The carry with these accumulators (and optionally state and inputs) replaced."""
        sl = self.slices
        acc = ca.vertcat(*[updates.get(name, self.acc[name]) for name in ACCUMULATORS])
        return ca.vertcat(self.x if x is None else x, self.u if u is None else u, acc,
                          self.symbol[sl["hopper"].start:])

    def node_position(self, weights) -> ca.SX:
        """The rim node (slope frame, 3-vector) picked by `weights` (one-hot over robots)."""
        return self.R + rotate(self.phi, ca.mtimes(self.nodes, weights))


def _stop(acc: dict, when, now, R) -> dict:
    """Accumulators of a running system that stops where `when` is 1, at `now` with the payload at R."""
    return {**acc, "running": acc["running"] - when, "stop_time": ca.if_else(when, now, acc["stop_time"]),
            "final_x": ca.if_else(when, R[0], acc["final_x"]), "final_y": ca.if_else(when, R[1], acc["final_y"])}


def _hop_thrust(p: _Carry, r, v):
    """The hopper's thrust before clipping: feed-forward m (a - f_g) - f_t along the closed-form path,
    f_t the kernel's eq. 2 towards the true node (payload held still), plus the flight software's PD
    gains on the plant's true state."""
    st, c = p.settings, p.c
    now = p.acc["frame"] * st["frame_dt"]
    s = ca.fmin(ca.fmax((now - p.hop_start * st["frame_dt"]) / st["hop_duration"], 0.0), 1.0)
    plan_r, plan_v, plan_a = hop_reference(s, p.hop_from, p.hop_to, st["hop_duration"], st["clearance"])
    tether, _ = tether_tension(plan_r, plan_v, p.node_position(p.hopper), ca.SX.zeros(3), c)
    own_r, own_v = ca.mtimes(r, p.hopper), ca.mtimes(v, p.hopper)
    return (c["robot_mass"] * (plan_a - gravity_vector(c)) - tether
            + st["position_gain"] * (plan_r - own_r) + st["velocity_gain"] * (plan_v - own_v))


def _before_physics(p: _Carry) -> ca.SX:
    """The time-limit stop, padding robots back on the payload's centre, the hopper's clipped thrust,
    its fuel and the fuel stop."""
    n, st, acc = p.robots, p.settings, p.acc
    now = acc["frame"] * st["frame_dt"]
    # The time limit: the per-frame loop ran frames 0 .. frame_limit - 1.
    acc = _stop(acc, acc["running"] * (acc["frame"] >= st["frame_limit"]), st["time_limit"], p.R)
    # Padding robots ride on the payload's centre so their slack tethers never pull.
    keep, pad = (1 - p.pad).T, p.pad.T
    r = ca.vertcat(keep * p.r[0, :] + pad * p.R[0], keep * p.r[1, :] + pad * p.R[1], p.r[2, :])
    v = p.v * ca.repmat(keep, 3, 1)
    anchor = ca.vertcat(keep * p.anchor[0, :] + pad * p.R[0], keep * p.anchor[1, :] + pad * p.R[1])
    thrust = _hop_thrust(p, r, v)
    magnitude = ca.norm_2(thrust)
    scale = ca.fmin(1.0, st["thrust_max"] / ca.fmax(magnitude, 1e-12))
    on = p.flying * acc["running"]
    acc = {**acc, "fuel": acc["fuel"] + on * magnitude * scale * st["frame_dt"]}
    spent = on * (acc["fuel"] >= st["fuel_budget"])
    acc = _stop(acc, spent, now + st["frame_dt"], p.R)
    thrust_all = ca.mtimes(thrust * scale * (on - spent), p.hopper.T)
    x = ca.vertcat(ca.vec(r), ca.vec(v), p.x[6 * n:])
    u = ca.vertcat(ca.vec(thrust_all), ca.vec(anchor), p.u[5 * n:])
    return p.with_accumulators(acc, x, u)


def _after_physics(p: _Carry) -> ca.SX:
    """Sample vartheta and the crossing tethers of a running system; count the frame."""
    n, acc, active, r, R = p.robots, p.acc, p.active, p.r, p.R
    # vartheta: the angle between -y and the line from the robots' centre of mass to the payload's centre.
    count = ca.fmax(ca.sum1(active), 1.0)
    line_x, line_y = R[0] - ca.dot(active, r[0, :].T) / count, R[1] - ca.dot(active, r[1, :].T) / count
    theta = ca.atan2(ca.fabs(line_x), -line_y) * (180.0 / np.pi)
    nodes = [R + rotate(p.phi, p.nodes[:, i]) for i in range(n)]
    crossing = 0
    for i, j in zip(*np.triu_indices(n, k=1), strict=True):
        crossing += active[i] * active[j] * segments_cross(
            (nodes[i][0], nodes[i][1]), (r[0, i], r[1, i]), (nodes[j][0], nodes[j][1]), (r[0, j], r[1, j]))
    running = acc["running"]
    return p.with_accumulators({
        "theta_sum": acc["theta_sum"] + running * theta, "samples": acc["samples"] + running,
        "theta_max": ca.if_else(running, ca.fmax(acc["theta_max"], theta), acc["theta_max"]),
        "crossing": acc["crossing"] + running * crossing * p.settings["frame_dt"], "frame": acc["frame"] + 1})


@lru_cache(maxsize=64)
def frame_functions(robots: int) -> tuple[ca.Function, ca.Function]:
    """(before, after) the physics of one control frame, for one system, as SX functions of the carry."""
    p = _Carry(robots)
    before = ca.Function(f"fit_before_n{robots}", [p.symbol], [_before_physics(p)], {"cse": True})
    after = ca.Function(f"fit_after_n{robots}", [p.symbol], [_after_physics(p)], {"cse": True})
    return before, after


def climb_name(robots: int, batch: int, substeps: int, calls_per_frame: int, frames: int) -> str:
    return f"fit_n{robots}_k{substeps}x{calls_per_frame}_f{frames}_b{batch}"


@lru_cache(maxsize=64)
def climb_expression(robots: int, batch: int, dt: float, substeps: int, calls_per_frame: int, frames: int
                     ) -> ca.Function:
    """The function (before compilation) advancing `batch` carries (CarryLayout columns) by `frames` frames."""
    layout = CarryLayout(robots)
    sl = layout.slices()
    before, after = frame_functions(robots)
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
    running = sl["acc"].start + ACCUMULATORS.index("running")
    one = ca.Function("fit_one", [inner], [switch(inner[running], inner)])
    mapped = one.map(batch)
    arguments = mapped.mx_in()
    return ca.Function(climb_name(robots, batch, substeps, calls_per_frame, frames), arguments,
                       mapped.call(arguments))


@lru_cache(maxsize=64)
def climb_function(robots: int, batch: int, dt: float, substeps: int, calls_per_frame: int, frames: int
                   ) -> ca.Function:
    """The native climb, from `craterhaul.native`'s cache (built on first use; interpreted without a
    compiler). The result pickles as a reference to its shared object, so workers load it in microseconds."""
    return compile_function(climb_expression(robots, batch, dt, substeps, calls_per_frame, frames))


class NativeClimb:
    """A climb function bound to a (batch x CarryLayout) array: `carry` is read and written in place."""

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
