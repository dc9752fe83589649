"""The plant on a relief (issue 15): contact along the local normal, friction along the surface, closed forms.

Each body's contact sees the tangent plane z = c + a x + b y given as its surface input
(`craterhaul.model.surface_gap`); a planar relief makes that plane exact, so the paper's closed
forms hold along its normal. On a curved relief the plant retakes the plane every frame.
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq

from craterhaul.messages import ActuatorCommand
from craterhaul.model import (
    CONSTANT_NAMES,
    InputLayout,
    PhysicalConstants,
    StateLayout,
    build_energy_function,
    build_step_function,
    system_derivative,
)
from craterhaul.profile import load_profile, profile_from_dict
from craterhaul.statics import node_positions_body
from craterhaul.terrain import Terrain, terrain_from_profile
from sim_hil.batch import BatchDynamics
from sim_hil.plant import Plant

PROFILE = profile_from_dict({})
CONSTANTS = PhysicalConstants.from_profile(PROFILE)
# A tangent plane leaning across and against the mean slope: z = c + a x + b y.
PLANE = (0.05, 0.3, -0.2)


def _normal(a: float, b: float) -> np.ndarray:
    return np.array([-a, -b, 1.0]) / math.sqrt(1 + a * a + b * b)


def _gap(position: np.ndarray, plane: tuple[float, float, float]) -> float:
    c, a, b = plane
    x, y, z = position
    return (z - c - a * x - b * y) / math.sqrt(1 + a * a + b * b)


def _robot_on(plane, constants: PhysicalConstants, dt: float, substeps: int, gap: float) -> BatchDynamics:
    """One free robot at `gap` over `plane`; its payload far above its own plane, its tether slack."""
    system = BatchDynamics(1, 1, dt, substeps)
    system.constants[0] = constants.as_vector()
    system.view("R")[0] = [0.0, 0.0, 50.0]
    system.view("hold")[0] = 0.0
    system.nodes[0] = [[1.0, 0.0]]
    system.surface[0, 0] = plane
    c, a, b = plane
    system.view("r")[0, 0] = [0.0, 0.0, c + gap * math.sqrt(1 + a * a + b * b)]
    return system


def _normal_weight(mass: float, constants: PhysicalConstants, a: float, b: float) -> float:
    return -mass * float(np.dot(constants.gravity_vector, _normal(a, b)))


def test_robot_on_a_tilted_tangent_plane_settles_at_the_static_penetration_along_its_normal():
    constants = dataclasses.replace(CONSTANTS, tether_rest_length=100.0)
    system = _robot_on(PLANE, constants, dt=1e-3, substeps=20, gap=0.0)
    for _ in range(200):  # 4 s: the robot slides down the plane (no friction on robots) while its contact settles
        system.advance()
    expected = (_normal_weight(constants.robot_mass, constants, *PLANE[1:]) / constants.contact_stiffness) ** (2 / 3)
    assert -_gap(system.view("r")[0, 0], PLANE) == pytest.approx(expected, rel=1e-4)
    # Not the mean plane's answer: the local normal carries less of the weight.
    flat = (constants.robot_mass * constants.gravity * math.cos(constants.slope)
            / constants.contact_stiffness) ** (2 / 3)
    assert abs(expected - flat) > 1e-3 * flat
    # It slid along the plane: its velocity has no part along the normal.
    velocity = system.view("v")[0, 0]
    assert np.linalg.norm(velocity) > 0.1
    assert abs(np.dot(velocity, _normal(*PLANE[1:]))) < 1e-6


def test_drop_onto_an_inclined_relief_reaches_the_hertz_depth_and_bounces_back_with_damping_off():
    constants = dataclasses.replace(CONSTANTS.without_dissipation(), tether_rest_length=100.0)
    height = 0.01
    system = _robot_on(PLANE, constants, dt=1e-5, substeps=20, gap=height)
    weight = _normal_weight(constants.robot_mass, constants, *PLANE[1:])
    # Work of the normal weight over height + delta = the Hertz energy 0.4 k_c delta^2.5.
    expected = brentq(lambda d: 0.4 * constants.contact_stiffness * d ** 2.5 - weight * (height + d), 0.0, 1.0)
    fall_s = math.sqrt(2 * height * constants.robot_mass / weight)
    gaps = []
    for _ in range(int((2 * fall_s + 0.1) / (1e-5 * 20))):  # down, the contact (50 ms), up past the apex
        system.advance()
        gaps.append(_gap(system.view("r")[0, 0], PLANE))
    deepest = int(np.argmin(gaps))
    assert -gaps[deepest] == pytest.approx(expected, rel=2e-3)
    assert max(gaps[deepest:]) == pytest.approx(height, rel=2e-3)  # back up to where it fell from


def _bumps(slope_deg: float) -> Terrain:
    """A relief of smooth bumps, 2 cm high over 1.2 m, on a 12 x 12 m grid at 2 cm."""
    x = np.arange(601) * 0.02
    gx, gy = np.meshgrid(x, x)
    relief = 0.02 * np.sin(2 * np.pi * gx / 1.2) * np.cos(2 * np.pi * gy / 1.7)
    return Terrain(relief, 0.02, source="bumps", mean_slope_deg=slope_deg)


def test_energy_is_conserved_with_damping_off_on_a_curved_relief():
    constants = dataclasses.replace(CONSTANTS.without_dissipation(), tether_rest_length=100.0)
    terrain = _bumps(math.degrees(constants.slope))
    system = BatchDynamics(1, 1, 1e-3, 20)
    system.constants[0] = constants.as_vector()
    system.view("R")[0] = [0.0, 0.0, 50.0]
    system.view("hold")[0] = 0.0
    system.nodes[0] = [[1.0, 0.0]]
    c, a, b = terrain.plane_coefficients(2.0, 6.0)
    system.view("r")[0, 0] = [2.0, 6.0, c + a * 2.0 + b * 6.0 + 0.005]
    system.view("v")[0, 0] = [0.6, 0.4, 0.0]  # sliding across the bumps, bouncing on them
    energy = build_energy_function(1)

    def robot_energy() -> float:  # the payload (falling freely, far away) is left out
        state = system.state[0].copy()
        state[StateLayout(1).slices()["R"]] = 0.0
        state[StateLayout(1).slices()["V"]] = 0.0
        return float(energy(state, system.inputs[0], system.constants[0]))

    drift, distance, touched = 0.0, 0.0, 0
    system.surface[0, 0] = terrain.plane_coefficients(2.0, 6.0)
    start = robot_energy()
    for _ in range(150):  # 3 s
        x, y = system.view("r")[0, 0, :2]
        system.surface[0, 0] = terrain.plane_coefficients(x, y)  # the plant's rule: the plane where it is
        before = system.view("r")[0, 0].copy()
        system.advance()
        distance += float(np.linalg.norm(system.view("r")[0, 0, :2] - before[:2]))
        touched += _gap(system.view("r")[0, 0], system.surface[0, 0]) < 0
        drift = max(drift, abs(robot_energy() - start))
    kinetic = 0.5 * constants.robot_mass * 0.72
    assert distance > 1.0 and touched > 20  # it crossed bumps, in contact much of the way
    # The plane held over a frame misses the relief by kappa s^2 / 2 (kappa <= 0.02 (2 pi / 1.2)^2 + ...);
    # measured: drift well under 1 % of the kinetic energy.
    assert drift < 1e-2 * kinetic


def test_payload_friction_acts_only_along_the_surface():
    robots = 1
    constants = dataclasses.replace(CONSTANTS, tether_rest_length=100.0)
    state, inputs = np.zeros(StateLayout(robots).size), np.zeros(InputLayout(robots).size)
    s, u = StateLayout(robots).slices(), InputLayout(robots).slices()
    a, b = PLANE[1:]
    normal = _normal(a, b)
    inputs[u["surface"]] = [0.0, 0.0, 0.0, *PLANE]  # robot on the plane z = 0, payload on the tilted one
    inputs[u["nodes"]] = [1.0, 0.0]
    state[s["r"]] = [0.0, 0.0, 40.0]                # the robot far, its tether slack
    state[s["R"]] = [0.0, 0.0, PLANE[0] + 0.5]      # the payload above its plane: no contact
    derivative = ca.Function("f", [x := ca.SX.sym("x", state.size), w := ca.SX.sym("u", inputs.size),
                                   k := ca.SX.sym("c", len(CONSTANT_NAMES))], [system_derivative(x, w, k, robots)[0]])
    tangent = np.cross(normal, [1.0, 0.0, 0.0])
    for velocity, friction in ((2.0 * normal, np.zeros(3)),
                               (1.5 * tangent, -constants.payload_friction * 1.5 * tangent),
                               (1.5 * tangent + 2.0 * normal, -constants.payload_friction * 1.5 * tangent)):
        state[s["V"]] = velocity
        acceleration = np.asarray(derivative(state, inputs, constants.as_vector())).ravel()[s["V"]]
        np.testing.assert_allclose(acceleration, constants.gravity_vector + friction / constants.payload_mass,
                                   rtol=0, atol=1e-12)


def test_zero_surface_inputs_are_the_paper_plane_to_the_bit():
    robots = 3
    rng = np.random.default_rng(11)
    layout, inputs_layout = StateLayout(robots), InputLayout(robots)
    s, u = layout.slices(), inputs_layout.slices()
    terrain_step = build_step_function(robots, 1e-3, 20)
    plane_step = build_step_function(robots, 1e-3, 20, terrain=False)
    nodes = node_positions_body(PROFILE.robots.attach_angles_deg, PROFILE.payload.radius_m)
    for _ in range(20):
        x, w = np.zeros(layout.size), np.zeros(inputs_layout.size)
        x[s["r"]] = (np.column_stack([nodes * 2.2 + [3, 4], rng.normal(-5e-4, 1e-3, robots)])).ravel()
        x[s["v"]] = rng.normal(0, 0.3, 3 * robots)
        x[s["R"]] = [3 + rng.normal(0, 0.1), 4 + rng.normal(0, 0.1), rng.normal(-2e-3, 2e-3)]
        x[s["V"]] = rng.normal(0, 0.2, 3)
        x[s["phi"]], x[s["omega"]] = rng.normal(0, 0.2), rng.normal(0, 0.2)
        x[s["hold"]] = rng.random(robots) < 0.6
        w[u["thrust"]] = rng.normal(0, 5, 3 * robots)
        w[u["anchor"]] = (x[s["r"]].reshape(robots, 3)[:, :2] + rng.normal(0, 0.01, (robots, 2))).ravel()
        w[u["capacity"]] = rng.uniform(5, 40, robots)
        w[u["nodes"]] = nodes.ravel()
        c = CONSTANTS.as_vector()
        for ours, theirs in zip(terrain_step(x, w, c), plane_step(x, w, c), strict=True):
            assert np.array_equal(np.asarray(ours), np.asarray(theirs))


def _true_gap(terrain: Terrain, position: np.ndarray) -> float:
    """Gap to the relief itself (not a tangent plane) along its normal, to first order."""
    relief = float(terrain.height(position[0], position[1]))
    return (position[2] - relief) * float(terrain.surface_normal(position[0], position[1])[2])


def test_bodies_on_the_crater_patch_never_sink_deeper_than_contact_allows():
    profile = load_profile("mission_profiles/crater_wall_traverse.toml")
    plant = Plant(profile)
    c = plant.constants
    terrain = plant.terrain
    assert terrain is not None and np.any(terrain.heights)
    # Deepest a robot can be pushed: its full thrust plus its weight plus a taut tether's pull, all along the normal.
    push = profile.robots.thrust_max_n + c.robot_mass * c.gravity + c.tether_stiffness * 1.0
    robot_limit = (push / c.contact_stiffness) ** (2 / 3)
    payload_limit = ((c.payload_mass * c.gravity + 3 * c.tether_stiffness) / c.contact_stiffness) ** (2 / 3)
    deepest_robot = deepest_payload = 0.0
    frames = int(4.0 / plant.frame_period)
    for frame in range(frames):
        # Robot 0 lets go and is driven up-slope and into the rock; the others hold the payload.
        grip = "release" if frame == 0 else "keep"
        commands = [ActuatorCommand(robot=0, frame=frame, thrust=[2.0, 4.0, -6.0], grip=grip)]
        commands += [ActuatorCommand(robot=i, frame=frame, thrust=[0.0, 0.0, 0.0]) for i in range(1, plant.robots)]
        plant.step(commands)
        truth = plant.truth()
        deepest_robot = max(deepest_robot, *(-_true_gap(terrain, np.array(r)) for r in truth.robot_positions))
        deepest_payload = max(deepest_payload, -_true_gap(terrain, np.array(truth.payload_position)))
    moved = np.asarray(plant.truth().robot_positions[0])[:2] - np.asarray(plant.profile.payload.start)[:2]
    assert np.linalg.norm(moved) > 0.5  # robot 0 slid over the relief
    assert 0 < deepest_robot < robot_limit
    assert 0 < deepest_payload < payload_limit


def test_plant_starts_every_body_at_rest_on_the_crater_relief():
    profile = load_profile("mission_profiles/crater_wall_traverse.toml")
    terrain = terrain_from_profile(profile)
    plant = Plant(profile, terrain=terrain)
    c = plant.constants
    for i, position in enumerate(plant.truth().robot_positions):
        a, b = plant.dynamics.surface[0, i, 1:]
        expected = (_normal_weight(c.robot_mass, c, a, b) / c.contact_stiffness) ** (2 / 3)
        assert -plant.surface_gap(i) == pytest.approx(expected, rel=1e-9)
        assert abs(_true_gap(terrain, np.array(position)) + expected) < 1e-4
