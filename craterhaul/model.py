"""The paper's dynamics (section IV, eq. 1-4 and 8), written once as CasADi expressions.

Everything that needs the physics calls into this module: the plant simulator evaluates the
compiled step function numerically (batched over a leading axis of systems), and the hop
optimizer (eq. 9) uses the same `robot_forces` symbolically. Frames follow the paper: x across
the mean slope, y up it, z along the mean plane's normal (environment.slope_deg; gravity keeps the
paper's f_g). A body's position is its lowest point. The surface is a relief over the mean plane
(`craterhaul.terrain`): each body's contact sees the local tangent plane z = c + a x + b y, given as
an input per body (`InputLayout` "surface": c, a, b), so the compiled step stays small and
independent of the terrain; the plant takes the plane where each body is at the start of a frame.
The gap along that plane's normal (`surface_gap`) is where contact starts (gap 0). All-zero surface
inputs are the paper's plane z = 0, to the bit.

State of one system with N robots (`StateLayout`):
    r (N x 3) robot positions r_i, v (N x 3) velocities v_i,
    R (3) payload position, V (3) payload velocity, phi, omega (payload yaw and rate),
    hold (N): 1 while robot i's spines are engaged, 0 when released or slipped.
Inputs (`InputLayout`): thrust T_i (N x 3, newtons), grip anchor points (N x 2), capacity
f_load_i (N), nodes p_i (N x 2), surface (N + 1 bodies x 3: robots then payload).
Constants (`PhysicalConstants`): masses, tether, contact, grip and payload terms.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from craterhaul.checks import check_number
from craterhaul.profile import Profile

# A CasADi expression (SX in the step function and the hop NLP; numbers and arrays are taken too), and
# the constants by name (`_unpack_constants`).
Expr = ca.SX | ca.MX | ca.DM
Constants = dict[str, Expr]

# A tether shorter than this is treated as having no direction (avoids 0/0).
_LENGTH_EPSILON = 1e-9


_POSITIVE_CONSTANTS = frozenset({"robot_mass", "payload_mass", "payload_inertia"})


@dataclass(frozen=True)
class PhysicalConstants:
    """The physical constants of one system; field names follow the paper's symbols."""

    robot_mass: float            # m_r
    payload_mass: float          # M
    payload_inertia: float       # I
    tether_stiffness: float      # k_t
    tether_damping: float        # c_t
    tether_rest_length: float    # l_0
    contact_stiffness: float     # k_c (N/m^1.5)
    contact_damping: float       # c_c
    payload_friction: float      # mu_v
    torsion_stiffness: float     # k_r
    torsion_damping: float       # c_r
    gravity: float               # g
    slope: float                 # theta, radians
    grip_sigmoid_k: float        # k of eq. 8
    anchor_stiffness: float      # stiffness of engaged spines
    anchor_damping: float        # damping of engaged spines

    def __post_init__(self) -> None:
        # A profile is checked when loaded; constants built by hand (or by dataclasses.replace) are
        # checked here, since a negative mass or a NaN only shows later as a state full of NaN.
        for name, value in dataclasses.asdict(self).items():
            if not math.isfinite(value):
                raise ValueError(f"PhysicalConstants.{name} = {value!r}: must be finite")
            positive = name in _POSITIVE_CONSTANTS
            if value < 0 or (positive and value == 0):
                raise ValueError(f"PhysicalConstants.{name} = {value!r}: must be {'> 0' if positive else '>= 0'}")
        if self.slope >= math.pi / 2:
            raise ValueError(f"PhysicalConstants.slope = {self.slope!r}: must be below pi/2 (radians)")

    @classmethod
    def from_profile(cls, profile: Profile) -> PhysicalConstants:
        return cls(
            robot_mass=profile.robots.mass_kg,
            payload_mass=profile.payload.mass_kg,
            payload_inertia=profile.payload.inertia_kg_m2,
            tether_stiffness=profile.tether.stiffness_n_m,
            tether_damping=profile.tether.damping_n_s_m,
            tether_rest_length=profile.tether.rest_length_m,
            contact_stiffness=profile.contact.stiffness_n_m15,
            contact_damping=profile.contact.damping_n_s_m,
            payload_friction=profile.payload.friction_n_s_m,
            torsion_stiffness=profile.payload.torsion_stiffness_n_m_rad,
            torsion_damping=profile.payload.torsion_damping_n_m_s_rad,
            gravity=profile.environment.gravity_m_s2,
            slope=float(np.radians(profile.environment.slope_deg)),
            grip_sigmoid_k=profile.grip.sigmoid_k_per_n,
            anchor_stiffness=profile.grip.anchor_stiffness_n_m,
            anchor_damping=profile.grip.anchor_damping_n_s_m,
        )

    def as_vector(self) -> np.ndarray:
        return np.array(dataclasses.astuple(self), dtype=float)

    def without_dissipation(self) -> PhysicalConstants:
        """The same system with every damper and friction term off (for energy checks)."""
        return dataclasses.replace(self, tether_damping=0.0, contact_damping=0.0, payload_friction=0.0,
                                   torsion_damping=0.0, anchor_damping=0.0)

    @functools.cached_property
    def gravity_vector(self) -> np.ndarray:
        """f_g = [0, -g sin(theta), -g cos(theta)]; computed once (the flight software reads it every tick) and
        read-only, since every caller shares it."""
        vector = np.array([0.0, -self.gravity * np.sin(self.slope), -self.gravity * np.cos(self.slope)])
        vector.flags.writeable = False
        return vector


CONSTANT_NAMES = tuple(f.name for f in dataclasses.fields(PhysicalConstants))


def _unpack_constants(c: Expr) -> Constants:
    return {name: c[i] for i, name in enumerate(CONSTANT_NAMES)}


@dataclass(frozen=True)
class StateLayout:
    """Where each quantity sits in the flat state vector of a system with `robots` robots."""

    robots: int

    @property
    def size(self) -> int:
        return 6 * self.robots + 8 + self.robots

    def slices(self) -> dict[str, slice]:
        n = self.robots
        return {"r": slice(0, 3 * n), "v": slice(3 * n, 6 * n), "R": slice(6 * n, 6 * n + 3),
                "V": slice(6 * n + 3, 6 * n + 6), "phi": slice(6 * n + 6, 6 * n + 7),
                "omega": slice(6 * n + 7, 6 * n + 8), "hold": slice(6 * n + 8, 7 * n + 8)}

    def pack(self, r, v, R, V, phi, omega, hold) -> np.ndarray:
        return np.concatenate([np.ravel(r), np.ravel(v), np.ravel(R), np.ravel(V), [phi], [omega],
                               np.ravel(hold)]).astype(float)


@dataclass(frozen=True)
class InputLayout:
    """Where each input sits: thrust (N x 3), anchors (N x 2), capacity f_load (N), nodes p_i (N x 2),
    surface ((N + 1) x 3: the tangent plane z = c + a x + b y under each robot, then the payload; zeros: the plane)."""

    robots: int

    @property
    def size(self) -> int:
        return 8 * self.robots + 3 * (self.robots + 1)

    def slices(self) -> dict[str, slice]:
        n = self.robots
        return {"thrust": slice(0, 3 * n), "anchor": slice(3 * n, 5 * n),
                "capacity": slice(5 * n, 6 * n), "nodes": slice(6 * n, 8 * n),
                "surface": slice(8 * n, 11 * n + 3)}


# ---------------------------------------------------------------------------------------------
# The force laws, each once.


def gravity_vector(c: Constants) -> Expr:
    """f_g = [0, -g sin(theta), -g cos(theta)] (an acceleration)."""
    return ca.vertcat(0, -c["gravity"] * ca.sin(c["slope"]), -c["gravity"] * ca.cos(c["slope"]))


def _smooth_max0(value, width):
    """max(0, value), rounded over `width` so a gradient-based solver sees a smooth function."""
    return 0.5 * (value + ca.sqrt(value**2 + width**2))


def tether_tension(robot_position: Expr, robot_velocity: Expr, node_position: Expr, node_velocity: Expr,
                   c: Constants, smoothing: float = 0.0) -> tuple[Expr, Expr]:
    """Eq. 2: Kelvin-Voigt tether, tension only. Returns (force on the robot, tension magnitude).

    l_i = node - r_i points from the robot to its node on the payload rim; the tether pulls the
    robot along u_i = l_i / |l_i| and the payload the opposite way. A slack tether (|l_i| <= l_0)
    carries nothing whatever its rate, and the damping term may lower the tension but never make
    it push: the magnitude is clamped at zero. `smoothing` (metres) rounds both switches for the
    hop optimizer, whose solver needs derivatives; the plant uses the exact law (smoothing 0).
    """
    l = node_position - robot_position
    l_dot = node_velocity - robot_velocity
    length = ca.sqrt(ca.sumsqr(l) + _LENGTH_EPSILON**2)
    stretch = length - c["tether_rest_length"]
    stretch_rate = ca.dot(l, l_dot) / length
    if smoothing > 0:
        taut = 0.5 * (1 + ca.tanh(stretch / smoothing))
        elastic = c["tether_stiffness"] * _smooth_max0(stretch, smoothing)
        magnitude = _smooth_max0(elastic + c["tether_damping"] * stretch_rate * taut,
                                 c["tether_stiffness"] * smoothing)
    else:
        magnitude = ca.if_else(
            stretch > 0, ca.fmax(0, c["tether_stiffness"] * stretch + c["tether_damping"] * stretch_rate), 0)
    return magnitude * l / length, magnitude


def surface_gap(position: Expr, surface: Expr | None) -> tuple[Expr, Expr | None]:
    """(gap, unit normal) of a point over the tangent plane z = c + a x + b y, surface = (c, a, b).

    The gap is the signed distance along the plane's normal n = (-a, -b, 1) / sqrt(1 + a^2 + b^2):
    (z - c - a x - b y) / sqrt(1 + a^2 + b^2). surface None: the plane z = 0 written as the paper does
    (gap z, normal None meaning +z); zeros give the same numbers to the bit. Within one frame the
    plane is held: on a relief of curvature kappa a body that moved s from where it was taken sees
    its gap off by at most kappa s^2 / 2 (docs/model.md).
    """
    if surface is None:
        return position[2], None
    slope_x, slope_y = surface[1], surface[2]
    # 1 / norm depends on the inputs only: in a step function common-subexpression elimination computes it
    # once a frame, and each substep multiplies.
    inverse = 1 / ca.sqrt(1 + slope_x * slope_x + slope_y * slope_y)
    gap = (position[2] - surface[0] - slope_x * position[0] - slope_y * position[1]) * inverse
    return gap, ca.vertcat(-slope_x * inverse, -slope_y * inverse, inverse)


def _along(magnitude: Expr, normal: Expr | None) -> Expr:
    """A force of `magnitude` along the surface normal (None: +z)."""
    return ca.vertcat(0, 0, magnitude) if normal is None else magnitude * normal


def _normal_component(vector: Expr, normal: Expr | None) -> Expr:
    return vector[2] if normal is None else ca.dot(normal, vector)


def contact_force(height: Expr, normal_velocity: Expr, c: Constants) -> Expr:
    """Eq. 3: Hertz contact with n = 3/2 plus damping, its magnitude along the surface normal; it never pulls.

    The penetration delta = -height (the gap of `surface_gap`); delta_dot = -normal_velocity.
    """
    delta = ca.fmax(0, -height)
    force = c["contact_stiffness"] * delta * ca.sqrt(delta) - c["contact_damping"] * normal_velocity
    return ca.if_else(delta > 0, ca.fmax(0, force), 0)


def grip_force(robot_position: Expr, robot_velocity: Expr, anchor: Expr, capacity: Expr, hold: Expr,
               c: Constants) -> tuple[Expr, Expr]:
    """Eq. 8, read physically: engaged spines hold the robot up to their capacity f_load.

    The engaged spines act as a stiff tangential spring-damper to the point where they caught.
    The force they can bear is gated by the sigmoid of eq. 8 with steepness k: full while the
    load is well below f_load, half at f_load, nothing past it. Returns (force, load magnitude);
    the caller latches `hold` to 0 once the load passes f_load (the spines slip).
    """
    offset = robot_position[0:2] - anchor
    tangential = -c["anchor_stiffness"] * offset - c["anchor_damping"] * robot_velocity[0:2]
    load = ca.sqrt(ca.sumsqr(tangential) + _LENGTH_EPSILON**2)
    gate = 1 / (1 + ca.exp(-c["grip_sigmoid_k"] * (capacity - load)))
    force = hold * gate * tangential
    return ca.vertcat(force, 0), hold * load


def rotate(phi: Expr, node: Expr) -> Expr:
    """A^T p_i: a node on the payload rim (body frame, 2-D) in the slope frame, as a 3-vector."""
    return ca.vertcat(ca.cos(phi) * node[0] - ca.sin(phi) * node[1],
                      ca.sin(phi) * node[0] + ca.cos(phi) * node[1], 0)


def robot_forces(robot_position: Expr, robot_velocity: Expr, thrust: Expr, node_position: Expr, node_velocity: Expr,
                 anchor: Expr, capacity: Expr, hold: Expr, c: Constants,
                 surface: Expr | None = None) -> tuple[Expr, Expr, Expr, Expr]:
    """Every force on robot i of eq. 1 except gravity: tether, contact, grip and thrust T.

    Eq. 1 writes u = T / m_r added to forces; we read T as the thrust force, so the robot's
    acceleration is (f_t + m_r f_g + f_c + f_grip + T) / m_r. The contact acts along the normal of
    the tangent plane `surface` = (c, a, b) under the robot (None: the plane z = 0), and the grip's
    spring (x, y to its anchor) loses its part along that normal: the spines hold along the surface.
    Returns (total force, tether force on the robot, tension, grip load).
    """
    tether, tension = tether_tension(robot_position, robot_velocity, node_position, node_velocity, c)
    gap, normal = surface_gap(robot_position, surface)
    contact = contact_force(gap, _normal_component(robot_velocity, normal), c)
    grip, load = grip_force(robot_position, robot_velocity, anchor, capacity, hold, c)
    if normal is None:
        return tether + _along(contact, normal) + grip + thrust, tether, tension, load
    # Spines pull along the rock: the grip's part along the normal is taken out (the contact carries it),
    # folded into the one normal term. With a zero surface (normal +z, grip's z 0) the same numbers as above.
    total = tether + (contact - (normal[0] * grip[0] + normal[1] * grip[1])) * normal + grip + thrust
    return total, tether, tension, load


def _surfaces(inputs: Expr, robots: int, terrain: bool) -> list[Expr | None]:
    """Each body's tangent plane (c, a, b) from the inputs (robots, then the payload); None for the plane."""
    if not terrain:
        return [None] * (robots + 1)
    surface = inputs[InputLayout(robots).slices()["surface"]]
    return [surface[3 * k:3 * k + 3] for k in range(robots + 1)]


def system_derivative(state: Expr, inputs: Expr, constants: Expr, robots: int,
                      terrain: bool = True) -> tuple[Expr, Expr, Expr]:
    """Eq. 1 for the whole system: the time derivative of the state, plus diagnostics.

    Returns (state_dot, tensions (N), grip loads (N)). The hold flags have zero derivative; they
    change only through the slip latch in the step function. terrain False: every contact on the
    plane z = 0 as the paper writes it, the surface inputs unread (the reference the zeros must match).
    """
    c = _unpack_constants(constants)
    s, u = StateLayout(robots).slices(), InputLayout(robots).slices()
    r = ca.reshape(state[s["r"]], 3, robots)
    v = ca.reshape(state[s["v"]], 3, robots)
    R, V = state[s["R"]], state[s["V"]]
    phi, omega = state[s["phi"]], state[s["omega"]]
    hold = state[s["hold"]]
    thrust = ca.reshape(inputs[u["thrust"]], 3, robots)
    anchor = ca.reshape(inputs[u["anchor"]], 2, robots)
    capacity = inputs[u["capacity"]]
    nodes = ca.reshape(inputs[u["nodes"]], 2, robots)
    g = gravity_vector(c)
    surfaces = _surfaces(inputs, robots, terrain)

    robot_acc, tensions, loads = [], [], []
    payload_force = c["payload_mass"] * g
    payload_torque = -c["torsion_stiffness"] * phi - c["torsion_damping"] * omega
    for i in range(robots):
        arm = rotate(phi, nodes[:, i])
        node_position = R + arm
        node_velocity = V + ca.vertcat(-omega * arm[1], omega * arm[0], 0)
        force, tether_on_robot, tension, load = robot_forces(
            r[:, i], v[:, i], thrust[:, i], node_position, node_velocity, anchor[:, i], capacity[i], hold[i], c,
            surfaces[i])
        robot_acc.append(force / c["robot_mass"] + g)
        # The tether pulls the payload's node towards the robot: -f_t on the payload (eq. 1),
        # and its torque about the centre is arm x (-f_t), the z component of the planar cross.
        payload_force = payload_force - tether_on_robot
        payload_torque = payload_torque + arm[0] * (-tether_on_robot[1]) - arm[1] * (-tether_on_robot[0])
        tensions.append(tension)
        loads.append(load)
    gap, normal = surface_gap(R, surfaces[robots])
    normal_speed = _normal_component(V, normal)
    payload_contact = contact_force(gap, normal_speed, c)
    # Eq. 4 as printed (f_f = mu_v V) lacks the sign: viscous friction opposes the sliding motion,
    # the velocity's part along the surface (V less its normal part).
    sliding = ca.vertcat(V[0], V[1], 0) if normal is None else V - normal_speed * normal
    friction = -c["payload_friction"] * sliding
    payload_force = payload_force + _along(payload_contact, normal) + friction
    state_dot = ca.vertcat(ca.vec(v), ca.vec(ca.horzcat(*robot_acc)), V, payload_force / c["payload_mass"],
                           omega, payload_torque / c["payload_inertia"], ca.DM.zeros(robots))
    return state_dot, ca.vertcat(*tensions), ca.vertcat(*loads)


def mechanical_energy(state: Expr, inputs: Expr, constants: Expr, robots: int) -> Expr:
    """Kinetic plus potential energy (gravity, tethers, contacts on the input tangent planes, torsion, spines)."""
    c = _unpack_constants(constants)
    s, u = StateLayout(robots).slices(), InputLayout(robots).slices()
    r = ca.reshape(state[s["r"]], 3, robots)
    v = ca.reshape(state[s["v"]], 3, robots)
    R, V = state[s["R"]], state[s["V"]]
    phi, omega, hold = state[s["phi"]], state[s["omega"]], state[s["hold"]]
    anchor = ca.reshape(inputs[u["anchor"]], 2, robots)
    nodes = ca.reshape(inputs[u["nodes"]], 2, robots)
    g = gravity_vector(c)
    surfaces = _surfaces(inputs, robots, True)

    def contact_potential(position, surface):
        delta = ca.fmax(0, -surface_gap(position, surface)[0])
        return 0.4 * c["contact_stiffness"] * delta**2 * ca.sqrt(delta)

    energy = 0.5 * c["payload_mass"] * ca.sumsqr(V) + 0.5 * c["payload_inertia"] * omega**2
    energy += -c["payload_mass"] * ca.dot(g, R) + contact_potential(R, surfaces[robots])
    energy += 0.5 * c["torsion_stiffness"] * phi**2
    for i in range(robots):
        energy += 0.5 * c["robot_mass"] * ca.sumsqr(v[:, i]) - c["robot_mass"] * ca.dot(g, r[:, i])
        energy += contact_potential(r[:, i], surfaces[i])
        length = ca.norm_2(R + rotate(phi, nodes[:, i]) - r[:, i])
        stretch = ca.fmax(0, length - c["tether_rest_length"])
        energy += 0.5 * c["tether_stiffness"] * stretch**2
        energy += hold[i] * 0.5 * c["anchor_stiffness"] * ca.sumsqr(r[0:2, i] - anchor[:, i])
    return energy


# ---------------------------------------------------------------------------------------------
# Time stepping.

SCHEMES = ("verlet", "symplectic_euler")

# The most robot-steps (robots x physics steps) written out in one expression. Up to it an interval is
# unrolled, as one SX Function a caller may inline; beyond it the interval is a loop (`fold`) over a chunk
# of that size, so the generated C, and its build's time and memory, stay bounded whatever the profile's
# physics rate (at 100 kHz a 50 Hz frame has 2,000 steps: unrolled, its build ran for minutes at 1.7 GB).
UNROLLED_ROBOT_STEPS = 96


def build_step_function(robots: int, dt: float, substeps: int, scheme: str = "verlet",
                        unroll: int | None = None, terrain: bool = True) -> ca.Function:
    """One control interval: `substeps` fixed steps of `dt` with the inputs held, as one Function.

    `verlet` is velocity Verlet (kick-drift-kick, second order and symplectic for the conservative
    forces; velocity-dependent forces use the half-step velocity). `symplectic_euler` is first
    order and half the cost. After each substep a robot whose grip load passed its capacity
    f_load loses its hold (the spines slip) and keeps it lost until the executive grips again.

    Signature: (state, inputs, constants) -> (state_next, tensions, grip_loads); the tensions and grip
    loads are those of the last substep's force evaluation (at its end positions, before its slip latch).
    Up to `unroll` steps (default: `UNROLLED_ROBOT_STEPS` robot-steps) the Function is SX, the steps
    unrolled; beyond, MX looping over chunks of `unroll` steps: the same operations in the same order,
    so the same numbers to the bit. terrain False builds the plane-only reference (`system_derivative`).
    """
    if scheme not in SCHEMES:
        raise ValueError(f"integrator scheme {scheme!r}: must be one of {SCHEMES}")
    check_number("robots", robots, 1, integer=True)
    check_number("dt", dt)  # a zero, negative or NaN step builds, and steps nowhere or to NaN
    if substeps < 0:
        raise ValueError(f"substeps = {substeps!r}: must be >= 0")
    chunk = max(1, UNROLLED_ROBOT_STEPS // robots) if unroll is None else unroll
    if chunk < 1:
        raise ValueError(f"unroll = {unroll!r}: must be >= 1")
    if substeps <= chunk:
        return _unrolled_interval(robots, dt, substeps, scheme, terrain)
    return _looped_interval(robots, dt, substeps, scheme, chunk, terrain)


def _interval_symbols(robots: int) -> tuple[ca.SX, ca.SX, ca.SX]:
    return (ca.SX.sym("state", StateLayout(robots).size), ca.SX.sym("inputs", InputLayout(robots).size),
            ca.SX.sym("constants", len(CONSTANT_NAMES)))


def _interval_name(robots: int, substeps: int, scheme: str, terrain: bool = True) -> str:
    return f"step_n{robots}_k{substeps}_{scheme}" + ("" if terrain else "_plane")


class _Stepper:
    """The integrator's pieces over generalised coordinates q = (r, R, phi), q' = (v, V, omega)."""

    def __init__(self, robots: int, dt: float, scheme: str, inputs: ca.SX, constants: ca.SX, terrain: bool = True):
        self.robots, self.dt, self.scheme, self.inputs, self.constants = robots, dt, scheme, inputs, constants
        self.terrain = terrain
        self.slices = StateLayout(robots).slices()
        self.capacity = inputs[InputLayout(robots).slices()["capacity"]]

    def split(self, state: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        s = self.slices
        return (ca.vertcat(state[s["r"]], state[s["R"]], state[s["phi"]]),
                ca.vertcat(state[s["v"]], state[s["V"]], state[s["omega"]]), state[s["hold"]])

    def assemble(self, q: Expr, qd: Expr, hold: Expr) -> Expr:
        n3 = 3 * self.robots
        return ca.vertcat(q[0:n3], qd[0:n3], q[n3:n3 + 3], qd[n3:n3 + 3], q[n3 + 3], qd[n3 + 3], hold)

    def acceleration(self, q: ca.SX, qd: ca.SX, hold: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        """(q'', tensions, grip loads) at this state."""
        s = self.slices
        xdot, tensions, loads = system_derivative(self.assemble(q, qd, hold), self.inputs, self.constants,
                                                  self.robots, self.terrain)
        return ca.vertcat(xdot[s["v"]], xdot[s["V"]], xdot[s["omega"]]), tensions, loads

    def steps(self, count: int, q, qd, acc, hold, tensions, loads) -> tuple[ca.SX, ...]:
        """`count` physics steps from (q, q', q'' at q, hold), each ending with the slip latch."""
        dt = self.dt
        for _ in range(count):
            if self.scheme == "verlet":
                half = qd + 0.5 * dt * acc
                q = q + dt * half
                acc, tensions, loads = self.acceleration(q, half, hold)
                qd = half + 0.5 * dt * acc
            else:
                qd = qd + dt * acc
                q = q + dt * qd
                acc, tensions, loads = self.acceleration(q, qd, hold)
            hold = hold * (loads < self.capacity)
        return q, qd, acc, hold, tensions, loads


def _unrolled_interval(robots: int, dt: float, substeps: int, scheme: str, terrain: bool = True) -> ca.Function:
    x, u, c = _interval_symbols(robots)
    stepper = _Stepper(robots, dt, scheme, u, c, terrain)
    q, qd, hold = stepper.split(x)
    acc, tensions, loads = stepper.acceleration(q, qd, hold)
    q, qd, acc, hold, tensions, loads = stepper.steps(substeps, q, qd, acc, hold, tensions, loads)
    return ca.Function(_interval_name(robots, substeps, scheme, terrain), [x, u, c],
                       [stepper.assemble(q, qd, hold), tensions, loads],
                       ["state", "inputs", "constants"], ["state_next", "tensions", "grip_loads"])


# CasADi writes `fold(n)` as calls in a tree of ten a level and keeps every call's result (memory grows
# with n); folds of at most this many calls, nested by the digits of the count, keep it logarithmic.
_FOLD_BASE = 10


def _repeated(body: ca.Function, count: int, value: ca.MX) -> ca.MX:
    """`body` (carry -> carry) applied `count` times to `value`: generated code and memory O(log count)."""
    power = body  # body applied _FOLD_BASE ** digit-position times
    while count:
        count, digit = divmod(count, _FOLD_BASE)
        if digit:
            value = power.fold(digit)(value)
        if count:
            power = power.fold(_FOLD_BASE)
    return value


def _looped_interval(robots: int, dt: float, substeps: int, scheme: str, chunk: int,
                     terrain: bool = True) -> ca.Function:
    """The interval as loops: a chunk of `chunk` unrolled steps repeated, then one step for the rest.

    The loop carries (q, q', q'', hold, tensions, grip loads) with the inputs and constants, so the
    chunk is one Function of one argument and the generated C holds it once.
    """
    x, u, c = _interval_symbols(robots)
    stepper = _Stepper(robots, dt, scheme, u, c, terrain)
    q, qd, hold = stepper.split(x)
    acc, tensions, loads = stepper.acceleration(q, qd, hold)
    sizes = [q.numel(), q.numel(), q.numel(), robots, robots, robots, u.numel(), c.numel()]
    carry = ca.SX.sym("carry", sum(sizes))
    ends = [int(end) for end in np.cumsum([0, *sizes])]

    def carried(count: int) -> ca.Function:
        parts = ca.vertsplit(carry, ends)
        inner = _Stepper(robots, dt, scheme, parts[6], parts[7], terrain)
        moved = inner.steps(count, *parts[:6])
        return ca.Function(f"{_interval_name(robots, count, scheme, terrain)}_carried", [carry],
                           [ca.vertcat(*moved, parts[6], parts[7])], {"cse": True})

    start = ca.Function(f"{_interval_name(robots, 0, scheme, terrain)}_carry", [x, u, c],
                        [ca.vertcat(q, qd, acc, hold, tensions, loads, u, c)])
    state, inputs, constants = (ca.MX.sym(name, size) for name, size in
                                (("state", x.numel()), ("inputs", u.numel()), ("constants", c.numel())))
    value = _repeated(carried(chunk), substeps // chunk, start(state, inputs, constants))
    if substeps % chunk:  # the rest one step at a time: a loop too, so the C holds no second chunk
        value = _repeated(carried(1), substeps % chunk, value)
    q, qd, _, hold, tensions, loads, _, _ = ca.vertsplit(value, ends)
    return ca.Function(_interval_name(robots, substeps, scheme, terrain), [state, inputs, constants],
                       [stepper.assemble(q, qd, hold), tensions, loads],
                       ["state", "inputs", "constants"], ["state_next", "tensions", "grip_loads"])


def build_energy_function(robots: int) -> ca.Function:
    """(state, inputs, constants) -> mechanical energy, for invariant checks."""
    x = ca.SX.sym("state", StateLayout(robots).size)
    u = ca.SX.sym("inputs", InputLayout(robots).size)
    c = ca.SX.sym("constants", len(CONSTANT_NAMES))
    return ca.Function(f"energy_n{robots}", [x, u, c], [mechanical_energy(x, u, c, robots)])
