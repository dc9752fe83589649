"""The plant: the world one robot team lives in, stepped one flight-software frame at a time.

`Plant.step(commands)` takes every robot's `ActuatorCommand` for the current frame, applies the
actuator models (thrust limit, grip actuation and release times), advances the
dynamics by one frame, and returns each robot's `SensorFrame` and the `PlantTruth`. It owns no
clock and does no I/O: the in-process simulator and the Zenoh plant node both drive it.

The bodies move on the profile's terrain (`craterhaul.terrain.terrain_from_profile`, the slope frame of
environment.slope_deg): at the start of every frame the plant gives each robot and the payload the
tangent plane of the relief under it (a lookup in the same native call as the step, `BatchDynamics(surface=)`),
and the compiled step puts the Hertz
contact along that plane's normal and the payload's friction along it (docs/model.md, "Terrain").
On the plane terrain (relief 0) the plant steps the paper's plane-only step (`terrain=False`), the surface inputs
stay zero, and the paper's climbs are unchanged to the bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from craterhaul.messages import GRIP_COMMANDS, ActuatorCommand, PlantTruth, SensorFrame, command_problem
from craterhaul.model import PhysicalConstants
from craterhaul.profile import Profile
from craterhaul.statics import (
    BALANCE_TOLERANCE,
    initial_robot_positions,
    node_positions_body,
    rest_penetration,
    unbalanced_pull,
)
from craterhaul.terrain import Terrain, terrain_from_profile
from sim_hil.batch import BatchDynamics
from sim_hil.sensors import CONTACT_HEIGHT_M, build_sensor_function

# How long deployed spines wait for a touchdown before the attempt counts as failed.
ENGAGE_WINDOW_S = 0.5
# Frames of sensor noise drawn at once: one Generator call per block instead of one per frame, the same numbers in
# the same order (a Generator's standard normals are the same drawn in one call or frame by frame).
NOISE_BLOCK_FRAMES = 250


def _command_problem(command: ActuatorCommand, robots: int, commanded: set[int]) -> str | None:
    """Why the plant cannot apply `command` this frame (None: it can)."""
    if not (type(command.robot) is int and 0 <= command.robot < robots):
        return f"no robot {command.robot!r} in a team of {robots}"
    if command.robot in commanded:
        return "a second command in one frame"
    return command_problem(command)


def check_world(profile: Profile) -> None:
    """Refuse what the plant would refuse of the profile's world, before a run writes anything: a terrain
    that folds over the mean plane (`terrain_from_profile` names where) and a grip surface of a material
    the grip model does not know. The profile loader cannot check these (it sits below the models)."""
    from craterhaul.errors import UserError

    terrain_from_profile(profile)  # cached: the plant built later takes the same object
    _check_tethers_hold(profile)
    if profile.grip.use_surface:
        from sim_hil.grip.materials import MATERIALS

        if profile.surface.material not in MATERIALS:
            raise UserError(f"surface.material = {profile.surface.material!r}: must be one of "
                            f"{', '.join(MATERIALS)}")


def _check_tethers_hold(profile: Profile) -> None:
    """On the plane the team's formation is the least-norm stretches of the tethers as attached: tethers none of
    which pulls up the slope leave the payload sliding, and the team hops after it to the time limit. (On a terrain
    the start formation is turned to face the pull, `craterhaul.statics.equilibrium_formation`.)"""
    if profile.terrain.model != "plane":
        return
    from craterhaul.errors import UserError

    constants = PhysicalConstants.from_profile(profile)
    nodes = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m)
    weight = constants.payload_mass * float(np.linalg.norm(constants.gravity_vector[:2]))
    left = unbalanced_pull(nodes, constants)
    if left > BALANCE_TOLERANCE * weight + 1e-9:
        raise UserError(f"robots.attach_angles_deg = {list(profile.robots.attach_angles_deg)!r}: the tethers cannot "
                        f"hold the payload on the slope ({left:.3g} N of its {weight:.3g} N weight along the slope "
                        "left unbalanced); some must pull up it (angles between 0 and 180 deg)")


def capacity_source(profile: Profile) -> Callable[[np.random.Generator], float]:
    """How each grip attempt's capacity f_load is drawn: the surface model, or the profile's constant."""
    if profile.grip.use_surface:
        from sim_hil.grip.capacity import GripCapacityModel

        # The same surface `craterhaul grip` analyses: its seed is added to the run's (docs/grip.md).
        return GripCapacityModel.from_section(profile.surface,
                                              seed=profile.mission.seed + profile.surface.seed).draw
    constant = profile.grip.capacity_n
    return lambda rng: constant


@dataclass
class _Spines:
    """Actuator state of one robot's spines."""

    phase: str = "engaged"      # free, engaging, engaged, releasing
    timer_s: float = 0.0


class Plant:
    """One system: N robots, one payload, their sensors and actuators (see module docstring)."""

    def __init__(self, profile: Profile, scheme: str = "verlet", terrain: Terrain | None = None):
        """`terrain`: the slope-frame surface to live on (default: the profile's, `terrain_from_profile`)."""
        self.profile = profile
        self.constants = PhysicalConstants.from_profile(profile)
        self.terrain = terrain_from_profile(profile) if terrain is None else terrain
        if abs(self.terrain.mean_slope_deg - profile.environment.slope_deg) > 1e-9:
            raise ValueError(f"terrain {self.terrain.source!r} is tilted {self.terrain.mean_slope_deg:g} deg, "
                             f"environment.slope_deg is {profile.environment.slope_deg:g}: a slope-frame terrain "
                             "of the mission's mean plane is needed (terrain.to_slope_frame)")
        # Relief exactly 0 everywhere: the paper's plane, for which the surface inputs stay zero.
        self.flat = not np.any(self.terrain.heights)
        self.robots = profile.robots.count
        sim = profile.simulation
        self.dt = 1.0 / sim.physics_rate_hz
        self.substeps = int(round(sim.physics_rate_hz / sim.fsw_rate_hz))
        self.frame_period = self.dt * self.substeps
        sensors = profile.sensors
        self._beacons = np.asarray(sensors.beacons, dtype=float)
        # The sensor models run inside the dynamics' native call (sim_hil.sensors).
        # On the plane the step is the paper's (surface inputs unread, as fast as before the terrain came in).
        self.dynamics = BatchDynamics(self.robots, 1, self.dt, self.substeps, scheme, beacons=len(self._beacons),
                                      terrain=not self.flat, surface=None if self.flat else self.terrain)
        self.nodes = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m)
        sensor_seed, grip_seed = np.random.SeedSequence(profile.mission.seed).spawn(2)
        self._sensor_rng = np.random.default_rng(sensor_seed)
        self._grip_rng = np.random.default_rng(grip_seed)
        self._draw_capacity = capacity_source(profile)
        self._imu_bias = self._sensor_rng.normal(0, sensors.imu_bias_m_s2, (self.robots, 3))
        self._beacon_every = max(1, int(round(sim.fsw_rate_hz / sensors.beacon_rate_hz)))
        self._fix_every = max(1, int(round(sim.fsw_rate_hz / sensors.payload_fix_rate_hz)))
        self._hold_slice = self.dynamics.slices["hold"]
        self._hold = self.dynamics.state[0, self._hold_slice]  # views: the dynamics step these arrays in place
        self._thrust = self.dynamics.thrust[0]
        self._noise = self.dynamics.noise[0]  # the view the native step reads its draws from
        self._noise_block = np.zeros((NOISE_BLOCK_FRAMES, *self._noise.shape))
        self._noise_next = NOISE_BLOCK_FRAMES  # none drawn yet
        # Constant per run: what the IMU adds to the true acceleration (bias - f_g), the beacons, the sigmas.
        layout = self.dynamics.sensor_layout
        self.dynamics.sensor_parameters[0] = layout.parameters(
            self._imu_bias - self.constants.gravity_vector, self._beacons, imu_noise=sensors.imu_noise_m_s2,
            load_noise=sensors.load_cell_noise_n, tension_noise=sensors.tension_noise_n,
            beacon_noise=sensors.beacon_noise_m, fix_noise=sensors.payload_fix_noise_m)
        self._columns = layout.reading_slices()
        self.frame = 0
        self.time_s = 0.0
        self.spines = [_Spines() for _ in range(self.robots)]
        self.failed_engagements = 0
        # Grips each robot's spines have caught since the start (the one held at the start not counted): how the grip
        # faults tell a new grip from the one held, whatever capacities the two were drawn.
        self.grips_caught = [0] * self.robots
        self.slips = [0] * self.robots  # times each robot's engaged spines slipped off (truth, not its sensing)
        self._reset_state()

    def _reset_state(self) -> None:
        d = self.dynamics
        start = np.asarray(self.profile.payload.start, dtype=float)
        robots = initial_robot_positions(self.profile)
        d.view("r")[0] = robots
        d.view("R")[0] = [start[0], start[1], -rest_penetration(self.constants.payload_mass, self.constants)]
        if not self.flat:
            self._settle_on_surface()
        d.view("hold")[0] = 1.0
        d.anchor[0] = robots[:, :2]
        d.nodes[0] = self.nodes
        d.constants[0] = self.constants.as_vector()
        for i in range(self.robots):
            d.capacity[0, i] = self._draw_capacity(self._grip_rng)

    # ------------------------------------------------------------------------------------------
    # The surface under each body

    def _settle_on_surface(self) -> None:
        """Start every body at its static penetration along the local normal (k_c delta^1.5 = m g_n)."""
        d, c = self.dynamics, self.constants
        bodies = [*((d.view("r")[0, i], c.robot_mass) for i in range(self.robots)), (d.view("R")[0], c.payload_mass)]
        for body, (position, mass) in enumerate(bodies):
            position[2] = self.terrain.resting_height(position[0], position[1], mass, c.gravity_vector,
                                                      c.contact_stiffness)
            d.surface[0, body] = self.terrain.plane_coefficients(position[0], position[1])

    def surface_gap(self, robot: int) -> float:
        """Robot `robot`'s gap along the normal to the tangent plane the last frame used under it (taken where
        the robot was at that frame's start; m, negative: in contact). What the grip's touch test reads."""
        d = self.dynamics
        x, y, z = d.view("r")[0, robot].tolist()
        c, a, b = d.surface[0, robot].tolist()
        return (z - c - a * x - b * y) / math.sqrt(1 + a * a + b * b)

    def _apply_grip(self, robot: int, action: str) -> None:
        spines, d = self.spines[robot], self.dynamics
        if action == "engage" and spines.phase in ("free", "releasing"):
            spines.phase, spines.timer_s = "engaging", 0.0
        elif action == "release" and spines.phase in ("engaged", "engaging"):
            spines.phase, spines.timer_s = "releasing", 0.0
        grip = self.profile.grip
        if spines.phase == "engaging" and spines.timer_s >= grip.actuation_time_s:
            # Deployed spines catch at the first touch of the rock, or the attempt times out.
            position = d.view("r")[0, robot]
            if self.surface_gap(robot) <= CONTACT_HEIGHT_M:
                capacity = self._draw_capacity(self._grip_rng)  # faults act on it from outside (sim_hil/faults.py)
                if capacity > 0:
                    spines.phase = "engaged"
                    d.anchor[0, robot] = position[:2]  # on the surface: the spines catch where the foot is
                    d.capacity[0, robot] = capacity
                    d.view("hold")[0, robot] = 1.0
                    self.grips_caught[robot] += 1
                else:
                    self._fail_engagement(robot)
            elif spines.timer_s >= grip.actuation_time_s + ENGAGE_WINDOW_S:
                self._fail_engagement(robot)
        elif spines.phase == "releasing" and spines.timer_s >= grip.release_time_s:
            spines.phase = "free"
            d.view("hold")[0, robot] = 0.0

    def _fail_engagement(self, robot: int) -> None:
        self.failed_engagements += 1
        self.spines[robot].phase = "free"
        self.dynamics.view("hold")[0, robot] = 0.0

    def step(self, commands: list[ActuatorCommand]) -> list[SensorFrame]:
        """Advance one frame with these commands (exactly one per robot, any order); `truth()` on demand."""
        d = self.dynamics
        limit = self.profile.robots.thrust_max_n
        self._check_commands(commands)
        thrust, spines = self._thrust, self.spines
        for command in commands:
            tx, ty, tz = command.thrust
            magnitude = math.sqrt(tx * tx + ty * ty + tz * tz)
            if magnitude > limit:  # weak thrusters: sim_hil/faults.py
                scale = limit / magnitude
                tx, ty, tz = tx * scale, ty * scale, tz * scale
            thrust[command.robot] = (tx, ty, tz)
            if command.grip != "keep" or spines[command.robot].phase in ("engaging", "releasing"):
                self._apply_grip(command.robot, command.grip)
        self._draw_noise()
        d.advance()
        period = self.frame_period
        for robot, (spines, hold) in enumerate(zip(self.spines, self._hold.tolist(), strict=True)):
            spines.timer_s += period
            if hold < 0.5 and spines.phase == "engaged":
                spines.phase = "free"  # the spines slipped off: the robot must grip again
                self.slips[robot] += 1
        self.frame += 1
        self.time_s = self.frame * self.frame_period
        return self._frames(d.readings[0])

    def _draw_noise(self) -> None:
        """The next frame's standard normal draws (all its sensor noise; the native step scales it per column) into
        the buffer the step reads, from the block drawn last (`NOISE_BLOCK_FRAMES`)."""
        if self._noise_next == NOISE_BLOCK_FRAMES:
            self._sensor_rng.standard_normal(out=self._noise_block)
            self._noise_next = 0
        self._noise[...] = self._noise_block[self._noise_next]
        self._noise_next += 1

    def _check_commands(self, commands: list[ActuatorCommand]) -> None:
        """Every command checked before any is applied: a bad one changes nothing (one would spread NaN through the
        whole team). Most frames carry one good command per robot: three finite numbers and a grip word, which
        a sum and a look-up confirm; anything else is judged by `_command_problem`, which names the problem."""
        robots = len(self.spines)
        commanded: set[int] = set()
        for command in commands:
            robot, thrust = command.robot, command.thrust
            if (type(robot) is int and 0 <= robot < robots and robot not in commanded and type(thrust) is list
                    and len(thrust) == 3 and command.grip in GRIP_COMMANDS
                    and math.isfinite(thrust[0] + thrust[1] + thrust[2])):
                commanded.add(robot)
                continue
            problem = _command_problem(command, robots, commanded)
            if problem is not None:
                raise ValueError(f"command for robot {command.robot}, frame {command.frame}: {problem}")
            commanded.add(robot)
        if len(commanded) < robots:  # the thrust buffer keeps the last frame's: a robot left out would fire it on
            missing = sorted(set(range(robots)) - commanded)
            raise ValueError(f"commands for frame {self.frame}: none for robot(s) {missing} (each robot needs one a "
                             "frame; `sim_hil.lockstep.idle_command` for one that does not answer)")

    @property
    def released_count(self) -> int:
        """How many robots are not held by their spines right now (truth)."""
        return sum(1 for hold in self._hold.tolist() if hold < 0.5)

    # ------------------------------------------------------------------------------------------

    def _frames(self, readings: np.ndarray) -> list[SensorFrame]:
        """Each robot's SensorFrame from the readings rows; ranges and fixes only on their epochs."""
        ranging = self.frame % self._beacon_every == 0
        fixing = self.frame % self._fix_every == 0
        columns = self._columns
        force, direction = columns["specific_force"], columns["direction"]
        ranges, fix = columns["ranges"], columns["fix"]
        load, tension, contact = columns["spine_load"].start, columns["tension"].start, columns["contact"].start
        frame, time_s = self.frame, self.time_s
        # Positional, in SensorFrame's field order: built for every robot every frame.
        return [SensorFrame(i, frame, time_s, row[force], row[load], row[tension], row[direction], row[contact] > 0.5,
                            row[ranges] if ranging else None, row[fix] if fixing else None)
                for i, row in enumerate(readings.tolist())]

    def truth(self) -> PlantTruth:
        d = self.dynamics
        return PlantTruth(
            frame=self.frame, time_s=self.time_s,
            robot_positions=d.view("r")[0].tolist(), robot_velocities=d.view("v")[0].tolist(),
            payload_position=d.view("R")[0].tolist(), payload_velocity=d.view("V")[0].tolist(),
            payload_phi=float(d.view("phi")[0, 0]),
            hold=[h > 0.5 for h in self._hold.tolist()],  # floats compared: plain bools, no numpy scalars
            tensions_n=d.tensions[0].tolist(), grip_loads_n=d.grip_loads[0].tolist(),
            capacities_n=d.capacity[0].tolist(),
        )

    def sense_initial(self) -> list[SensorFrame]:
        """Frame 0: what the robots sense before any command (the plant at rest, no acceleration yet)."""
        d = self.dynamics
        self._draw_noise()
        sense = build_sensor_function(self.robots, len(self._beacons), self.frame_period)
        state = d.state[0]
        d.inputs[0, d.input_layout.slices()["surface"]] = d.surface[0].ravel()  # the foot switch's planes
        readings = sense(state, state, d.inputs[0], d.tensions[0], d.grip_loads[0], d.sensor_parameters[0],
                         d.noise[0].T)
        return self._frames(np.asarray(readings).T)
