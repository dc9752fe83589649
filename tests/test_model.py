"""Closed-form checks of the plant model (section IV): tethers, contact, energy, statics, grip."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from craterhaul.messages import ActuatorCommand
from craterhaul.model import CONSTANT_NAMES, PhysicalConstants, build_energy_function, tether_tension
from craterhaul.profile import profile_from_dict
from craterhaul.statics import node_positions_body
from sim_hil.batch import BatchDynamics
from sim_hil.plant import Plant

PROFILE = profile_from_dict({})
CONSTANTS = PhysicalConstants.from_profile(PROFILE)


def _constants_dict(constants: PhysicalConstants) -> dict:
    return dict(zip(CONSTANT_NAMES, constants.as_vector(), strict=True))


def _tension(robot, robot_velocity, node, node_velocity, constants=CONSTANTS):
    force, magnitude = tether_tension(ca.DM(robot), ca.DM(robot_velocity), ca.DM(node), ca.DM(node_velocity),
                                      _constants_dict(constants))
    return np.asarray(force).ravel(), float(magnitude)


@pytest.mark.parametrize("rate", [-50.0, -1.0, 0.0, 1.0, 50.0])
def test_slack_tether_pulls_with_zero_force_whatever_its_rate(rate):
    # Robot 0.6 m from its node (l_0 = 1 m), moving along the tether at `rate`.
    force, magnitude = _tension([0, 0, 0], [0, rate, 0], [0, 0.6, 0], [0, 0, 0])
    assert magnitude == 0.0 and np.all(force == 0.0)


def test_taut_tether_follows_kelvin_voigt_and_never_pushes():
    stretch = 0.2
    force, magnitude = _tension([0, 0, 0], [0, 0, 0], [0, 1 + stretch, 0], [0, 0, 0])
    assert magnitude == pytest.approx(CONSTANTS.tether_stiffness * stretch)
    assert force[1] > 0  # pulls the robot towards its node
    # Closing fast enough that k s + c s_dot < 0: the damper may not push.
    closing = 2 * CONSTANTS.tether_stiffness * stretch / CONSTANTS.tether_damping
    _, magnitude = _tension([0, 0, 0], [0, closing, 0], [0, 1 + stretch, 0], [0, 0, 0])
    assert magnitude == 0.0


def _single_robot_system(constants: PhysicalConstants, dt: float, substeps: int) -> BatchDynamics:
    """One robot far from a payload with a very long rest length: only contact acts on the robot."""
    system = BatchDynamics(1, 1, dt, substeps)
    system.constants[0] = constants.as_vector()
    system.view("R")[0] = [0.0, 0.0, 5.0]      # the payload floats far above: no contact
    system.view("hold")[0] = 0.0
    system.nodes[0] = [[1.0, 0.0]]
    return system


def test_hertz_bounce_without_damping_returns_at_incoming_speed_and_reaches_closed_form_depth():
    constants = dataclasses.replace(CONSTANTS.without_dissipation(), gravity=0.0, tether_rest_length=100.0)
    incoming = 0.5
    system = _single_robot_system(constants, dt=1e-5, substeps=10)
    system.view("v")[0, 0] = [0.0, 0.0, -incoming]
    deepest = 0.0
    for _ in range(2000):
        system.advance()
        deepest = max(deepest, -system.view("r")[0, 0, 2])
        if system.view("r")[0, 0, 2] > 1e-4:
            break
    expected = (5 * constants.robot_mass * incoming**2 / (4 * constants.contact_stiffness)) ** 0.4
    assert deepest == pytest.approx(expected, rel=2e-3)
    assert system.view("v")[0, 0, 2] == pytest.approx(incoming, rel=1e-3)


def test_contact_never_pulls():
    constants = dataclasses.replace(CONSTANTS, gravity=0.0, tether_rest_length=100.0)
    system = _single_robot_system(constants, dt=1e-4, substeps=10)
    system.view("r")[0, 0] = [0.0, 0.0, -0.001]
    system.view("v")[0, 0] = [0.0, 0.0, 3.0]       # leaving fast: the damper term is strongly negative
    system.advance()
    # With nothing else acting, a pulling contact would slow the robot down; it may only push.
    assert system.view("v")[0, 0, 2] >= 3.0 - 1e-12


def energy_drift(system: BatchDynamics, constants: PhysicalConstants, steps: int) -> tuple[float, float, float]:
    """Step `system` (one system, robots as built) `steps` frames: its mechanical energy at the start, the largest
    drift from it, and the largest kinetic energy of the bodies on the way (the scale the drift is judged by)."""
    energy = build_energy_function(system.robots)

    def total() -> float:
        return float(energy(system.state[0], system.inputs[0], system.constants[0]))

    start, drift, kinetic_scale = total(), 0.0, 0.0
    for _ in range(steps):
        system.advance()
        v, V = system.view("v")[0], system.view("V")[0]
        kinetic = 0.5 * constants.robot_mass * np.sum(v**2) + 0.5 * constants.payload_mass * np.sum(V**2)
        kinetic_scale = max(kinetic_scale, kinetic)
        drift = max(drift, abs(total() - start))
    return start, drift, kinetic_scale


def test_energy_is_conserved_with_every_damper_and_friction_off():
    constants = CONSTANTS.without_dissipation()
    robots = 3
    system = BatchDynamics(robots, 1, 1e-3, 10, "verlet")
    nodes = node_positions_body(PROFILE.robots.attach_angles_deg, PROFILE.payload.radius_m)
    system.constants[0] = constants.as_vector()
    system.nodes[0] = nodes
    rng = np.random.default_rng(4)
    # Robots flying above the slope on taut tethers, payload sliding: all forces conservative.
    system.view("r")[0] = np.column_stack([nodes * 2.3 + [3.0, 4.0], np.full(robots, 0.3)])
    system.view("v")[0] = rng.normal(0, 0.4, (robots, 3))
    system.view("R")[0] = [3.0, 4.0, 0.2]
    system.view("V")[0] = [0.1, -0.2, 0.0]
    system.view("omega")[0] = 0.3
    system.view("hold")[0] = 0.0
    start, drift, kinetic_scale = energy_drift(system, constants, 1000)  # 10 s
    # The tethers went taut and slack and the bodies touched down: energy moved between forms.
    assert kinetic_scale > 0.1
    # Relative to the whole mechanical energy (potential measured from the slope's origin)...
    assert drift / abs(start) < 1e-4
    # ...and, more strictly, to the kinetic energy that sloshed around.
    assert drift / kinetic_scale < 1e-4


def test_gripped_team_holds_payload_tensions_sum_to_weight_along_slope():
    plant = Plant(PROFILE)
    idle = [ActuatorCommand(robot=i, frame=0, thrust=[0.0, 0.0, 0.0]) for i in range(PROFILE.robots.count)]
    for _ in range(int(10.0 / plant.frame_period)):
        plant.step(idle)
    truth = plant.truth()
    R = np.asarray(truth.payload_position)
    robots = np.asarray(truth.robot_positions)
    along_slope = 0.0
    for i, tension in enumerate(truth.tensions_n):
        node = np.append(R[:2] + plant.nodes[i], R[2])
        direction = (robots[i] - node) / np.linalg.norm(robots[i] - node)
        along_slope += tension * direction[1]
    weight_along = CONSTANTS.payload_mass * CONSTANTS.gravity * np.sin(CONSTANTS.slope)
    assert along_slope == pytest.approx(weight_along, rel=1e-3)
    assert np.linalg.norm(truth.payload_velocity) < 1e-4
    assert all(truth.hold)


def _gripped_robot(capacity: float, pull: float) -> BatchDynamics:
    """One gripped robot, pulled along the slope by thrust `pull` (the payload far and slack)."""
    constants = dataclasses.replace(CONSTANTS, tether_rest_length=100.0)
    system = _single_robot_system(constants, dt=1e-3, substeps=10)
    system.view("r")[0, 0] = [0.0, 0.0, -0.0006]
    system.view("hold")[0] = 1.0
    system.anchor[0, 0] = [0.0, 0.0]
    system.capacity[0, 0] = capacity
    system.thrust[0, 0] = [0.0, pull, 0.0]
    return system


def test_grip_holds_below_its_capacity():
    system = _gripped_robot(capacity=5.0, pull=3.0)
    for _ in range(300):
        system.advance()
    assert system.view("hold")[0, 0] == 1.0
    offset = np.linalg.norm(system.view("r")[0, 0, :2])
    # Static: the spines bear thrust minus the slope's pull; the anchor spring stretches accordingly.
    expected = (3.0 - CONSTANTS.robot_mass * CONSTANTS.gravity * np.sin(CONSTANTS.slope)) / CONSTANTS.anchor_stiffness
    assert offset == pytest.approx(expected, rel=0.02)


def test_grip_slips_past_its_capacity_and_stays_slipped():
    system = _gripped_robot(capacity=2.0, pull=4.0)
    for _ in range(50):
        system.advance()
    assert system.view("hold")[0, 0] == 0.0
    assert system.view("v")[0, 0, 1] > 0.5  # it flies off under the thrust it could not resist


def test_batch_of_systems_steps_like_each_system_alone():
    batch = BatchDynamics(3, 4, 1e-3, 10)
    single = BatchDynamics(3, 1, 1e-3, 10)
    rng = np.random.default_rng(7)
    nodes = node_positions_body(PROFILE.robots.attach_angles_deg, PROFILE.payload.radius_m)
    states = []
    for b in range(4):
        batch.constants[b] = CONSTANTS.as_vector()
        batch.nodes[b] = nodes
        batch.view("r")[b] = np.column_stack([nodes * 2.1 + [3, 4], np.zeros(3)]) + rng.normal(0, 0.05, (3, 3))
        batch.view("R")[b] = [3, 4, 0]
        batch.thrust[b] = rng.normal(0, 2, (3, 3))
        states.append(batch.state[b].copy())
    for _ in range(20):
        batch.advance()
    for b in range(4):
        single.state[0] = states[b]
        single.inputs[0] = batch.inputs[b]
        single.constants[0] = batch.constants[b]
        for _ in range(20):
            single.advance()
        np.testing.assert_allclose(single.state[0], batch.state[b], rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad, problem", [
    ({"thrust": [float("nan"), 0.0, 0.0]}, "not three finite newtons"),
    ({"thrust": [float("inf"), 0.0, 0.0]}, "not three finite newtons"),
    ({"thrust": [1.0, 0.0]}, "not three finite newtons"),
    ({"robot": -1}, "no robot -1 in a team of 3"),
    ({"robot": 3}, "no robot 3 in a team of 3"),
    ({"robot": 0}, "a second command in one frame"),
    ({"grip": "grab"}, "grip 'grab': not one of keep, engage, release"),
])
def test_a_command_the_plant_cannot_apply_is_refused_and_changes_nothing(bad, problem):
    """One NaN thrust used to turn the whole team and the payload into NaN within a few frames."""
    plant = Plant(PROFILE)
    before = plant.dynamics.state.copy()
    commands = [ActuatorCommand(robot=i, frame=0, thrust=[0.0, 0.0, 0.0]) for i in range(2)]
    commands.append(dataclasses.replace(ActuatorCommand(robot=2, frame=0, thrust=[0.0, 0.0, 0.0]), **bad))
    with pytest.raises(ValueError, match=problem):
        plant.step(commands)
    assert np.array_equal(plant.dynamics.state, before) and plant.frame == 0
    assert np.array_equal(plant.dynamics.thrust, np.zeros_like(plant.dynamics.thrust))


def test_the_plant_grips_on_the_surface_the_grip_command_analyses():
    """Both draw from mission.seed + surface.seed (the plant used to leave surface.seed out)."""
    from sim_hil.grip.capacity import GripCapacityModel
    from sim_hil.plant import capacity_source

    def draws(profile, count: int = 20) -> list[float]:
        draw, rng = capacity_source(profile), np.random.default_rng(11)
        return [draw(rng) for _ in range(count)]

    base = {"mission": {"seed": 1}, "grip": {"use_surface": True}}
    seeded = profile_from_dict({**base, "surface": {"seed": 5}})
    model = GripCapacityModel.from_section(seeded.surface, seed=1 + 5)
    rng = np.random.default_rng(11)
    assert draws(seeded) == [model.draw(rng) for _ in range(20)]
    assert draws(seeded) != draws(profile_from_dict(base))


@pytest.mark.parametrize("field, value, message", [
    ("robot_mass", -1.0, "robot_mass = -1.0: must be > 0"),
    ("payload_mass", float("nan"), "payload_mass = nan: must be finite"),
    ("tether_stiffness", -5.0, "tether_stiffness = -5.0: must be >= 0"),
    ("slope", 2.0, "slope = 2.0: must be below pi/2"),
])
def test_constants_built_by_hand_are_checked_like_a_profile(field, value, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(CONSTANTS, **{field: value})
    assert dataclasses.replace(CONSTANTS, gravity=0.0).gravity == 0.0  # zero is a valid g (the tests use it)


def test_a_plant_from_a_profile_edited_in_python_is_checked_too():
    edited = dataclasses.replace(PROFILE, robots=dataclasses.replace(PROFILE.robots, mass_kg=-1.0))
    with pytest.raises(ValueError, match="robot_mass = -1.0"):
        Plant(edited)
