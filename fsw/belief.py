"""What one robot believes about the world: its own model, which may differ from the plant's.

A robot believes, it does not know. The plant integrates the world's constants; the flight software
(estimator, grip sensing, gait, hop optimizer, controller) uses only a `RobotBelief`: the physical
constants it assumes, where the rim beacons and its own start are, where the tethers attach on the
payload's rim, its thrust limit, its spines' actuation time and its sensors' noise. By default the
belief is the profile's values (`RobotBelief.from_profile`); overrides or `mismatched` factors express
a robot whose model is wrong, e.g. a payload 20% heavier than it thinks:

    belief = RobotBelief.from_profile(profile, 0).mismatched(payload_mass=1.2)

The ground it believes it climbs on is `terrain`: the profile's terrain (`craterhaul.terrain.terrain_from_profile`,
the slope frame), its own object (built once per profile in a process and shared read-only by that process's
robots), or None for the plane z = 0 of the paper (where every height below is 0.0, as before terrain existed).

Mission settings (the goal, the gait's step, the hop's duration and solver, the tunables) are not
beliefs: they come from the profile as they are.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from craterhaul.checks import check_number
from craterhaul.model import CONSTANT_NAMES, PhysicalConstants
from craterhaul.profile import Profile
from craterhaul.statics import SurfacePull, initial_robot_positions, node_positions_body
from craterhaul.terrain import Terrain, terrain_from_profile

Vector = tuple[float, ...]


@dataclass(frozen=True)
class RobotBelief:
    """Robot `robot`'s model of the world (see the module docstring); immutable, so it can be shared."""

    robot: int
    constants: PhysicalConstants           # m_r, M, k_t, l_0, g, theta, ... as the robot believes them
    start_position: Vector                 # its own r_i at the start (x, y, z), slope frame
    payload_start: Vector                  # R_0 (x, y, z): where the payload rests at the start
    attach_nodes: tuple[Vector, ...]       # p_i of every robot of the team, payload body frame (N x 2)
    beacons: tuple[Vector, ...]            # rim beacon positions (B x 3)
    thrust_max_n: float                    # ||T||_max of eq. 9
    grip_actuation_s: float                # from a grip command to the spines engaged
    imu_noise_m_s2: float                  # accelerometer white noise per sample (one sigma)
    imu_bias_m_s2: float                   # accelerometer bias (one sigma)
    beacon_noise_m: float                  # range noise (one sigma)
    terrain: Terrain | None = field(default=None, compare=False, repr=False)  # the ground; None: the plane

    def __post_init__(self) -> None:
        # Built by hand or by overrides: check here, since a bad value only shows later as a NaN estimate.
        # Points are stored as tuples of plain floats (the same numbers: float64 round-trips through float).
        check_number("RobotBelief.robot", self.robot, integer=True)
        for name, size in (("start_position", 3), ("payload_start", 3)):
            object.__setattr__(self, name, _point(f"RobotBelief.{name}", getattr(self, name), size))
        for name, size in (("attach_nodes", 2), ("beacons", 3)):
            points = tuple(_point(f"RobotBelief.{name}[{index}]", point, size)
                           for index, point in enumerate(getattr(self, name)))
            object.__setattr__(self, name, points)
        if self.robot >= len(self.attach_nodes):
            raise ValueError(f"RobotBelief.robot = {self.robot}: the team has {len(self.attach_nodes)} attach nodes")
        if len(self.beacons) < 3:
            raise ValueError(f"RobotBelief.beacons = {self.beacons!r}: need at least 3 beacons for a fix")
        check_number("RobotBelief.thrust_max_n", self.thrust_max_n)
        for name in ("grip_actuation_s", "imu_noise_m_s2", "imu_bias_m_s2", "beacon_noise_m"):
            check_number(f"RobotBelief.{name}", getattr(self, name), strict=False)

    @classmethod
    def from_profile(cls, profile: Profile, robot: int, **overrides: object) -> RobotBelief:
        """The profile's values for robot `robot`, except `overrides`: any field of `RobotBelief`, or of
        `PhysicalConstants` by name (payload_mass=12.0 replaces the believed payload mass)."""
        if not (isinstance(robot, int) and 0 <= robot < profile.robots.count):
            raise ValueError(f"robot = {robot!r}: the profile's robots are 0 to {profile.robots.count - 1}")
        constants_overrides = {name: overrides.pop(name) for name in list(overrides) if name in CONSTANT_NAMES}
        unknown = sorted(set(overrides) - {field.name for field in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"RobotBelief.from_profile: {unknown[0]!r} is neither a belief nor a physical constant")
        constants = dataclasses.replace(PhysicalConstants.from_profile(profile), **constants_overrides)
        if "start_position" not in overrides:  # the formation slot the plant also starts it at
            overrides["start_position"] = initial_robot_positions(profile)[robot]
        values = dict(
            robot=robot, constants=constants, payload_start=profile.payload.start,
            attach_nodes=node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m),
            beacons=profile.sensors.beacons, thrust_max_n=profile.robots.thrust_max_n,
            grip_actuation_s=profile.grip.actuation_time_s, imu_noise_m_s2=profile.sensors.imu_noise_m_s2,
            imu_bias_m_s2=profile.sensors.imu_bias_m_s2, beacon_noise_m=profile.sensors.beacon_noise_m,
            terrain=believed_terrain(profile))
        values.update(overrides)
        return cls(**values)

    def mismatched(self, **factors: float) -> RobotBelief:
        """The same belief with physical constants scaled by `factors` (payload_mass=1.2: 20% heavier)."""
        unknown = sorted(set(factors) - set(CONSTANT_NAMES))
        if unknown:
            raise ValueError(f"RobotBelief.mismatched: {unknown[0]!r} is not a physical constant "
                             f"(one of {', '.join(CONSTANT_NAMES)})")
        for name, factor in factors.items():
            check_number(f"model mismatch factor for {name}", factor, strict=False)
        scaled = {name: getattr(self.constants, name) * factor for name, factor in factors.items()}
        return dataclasses.replace(self, constants=dataclasses.replace(self.constants, **scaled))

    @property
    def nodes(self) -> np.ndarray:
        """The attach nodes as an (N x 2) array."""
        return np.array(self.attach_nodes, dtype=float)

    @property
    def robots(self) -> int:
        return len(self.attach_nodes)

    @property
    def payload_pull(self) -> SurfacePull | None:
        """Gravity's pull along the believed terrain on the payload (averaged over its disk, as the planner's),
        built once per terrain; None on the plane."""
        if self.terrain is None:
            return None
        key = (id(self.terrain), self.constants.gravity, self.attach_radius_m)
        if _PULLS.get("key") != key:
            _PULLS.update(key=key, pull=SurfacePull.of_terrain(self.terrain, self.constants.gravity,
                                                                self.attach_radius_m))
        return _PULLS["pull"]

    @property
    def attach_radius_m(self) -> float:
        """The payload's radius, as the believed attach nodes on its rim give it."""
        return float(np.hypot(*self.attach_nodes[0]))

    def surface_height(self, x: float, y: float) -> float:
        """The believed relief d at (x, y): 0.0 on the plane (and off the map, where nothing better is known)."""
        if self.terrain is None:
            return 0.0
        height = float(self.terrain.height(x, y))
        return height if math.isfinite(height) else 0.0

    def landing_height(self, x: float, y: float) -> float:
        """z where the robot comes to rest at (x, y): on a terrain its resting height (`Terrain.resting_height`,
        on the surface less its Hertz penetration); on the plane 0.0, the paper's hop target."""
        if self.terrain is None:
            return 0.0
        c = self.constants
        height = self.terrain.resting_height(x, y, c.robot_mass, c.gravity_vector, c.contact_stiffness)
        return height if math.isfinite(height) else 0.0


_TERRAINS: dict[tuple, Terrain] = {}
_PULLS: dict[str, object] = {}  # the newest believed terrain's payload pull (one mission at a time)


def believed_terrain(profile: Profile) -> Terrain | None:
    """The profile's terrain as the robots believe it (None for the plane), built once per profile here."""
    if profile.terrain.model == "plane":
        return None
    key = (profile.source, repr(profile.terrain), repr(profile.environment), profile.mission.seed)
    if key not in _TERRAINS:
        _TERRAINS.clear()  # one mission's terrain at a time: a campaign's runs would pile them up
        _TERRAINS[key] = terrain_from_profile(profile)
    return _TERRAINS[key]


def _point(name: str, values: object, size: int) -> Vector:
    """`values` as a tuple of `size` finite floats, or a ValueError naming `name`."""
    try:
        point = tuple(float(value) for value in np.asarray(values, dtype=float).ravel())
    except (TypeError, ValueError):
        point = ()
    if len(point) != size or not all(math.isfinite(value) for value in point):
        raise ValueError(f"{name} = {values!r}: must be {size} finite numbers")
    return point


def beliefs_for_faults(profile: Profile, faults: Sequence[object] | None = None) -> list[RobotBelief] | None:
    """Each robot's belief under the profile's `model_mismatch` faults (None: no robot's belief is wrong).

    A mismatch on `quantity` of its target robot: a physical constant believed (1 + magnitude) times the
    plant's (payload_mass 0.2: the payload believed 20% heavier), or the beacons or its own start believed
    magnitude metres further along x than they are. It holds from the start (docs/faults.md)."""
    from craterhaul.faults import MISMATCH_FACTORS, FaultKind

    faults = list(profile.faults if faults is None else faults)
    mismatches = [fault for fault in faults if fault.kind == FaultKind.MODEL_MISMATCH]
    if not mismatches:
        return None
    beliefs = [RobotBelief.from_profile(profile, robot) for robot in range(profile.robots.count)]
    for fault in mismatches:
        belief = beliefs[fault.target]
        if fault.quantity in MISMATCH_FACTORS:
            belief = belief.mismatched(**{MISMATCH_FACTORS[fault.quantity]: 1.0 + fault.magnitude})
        elif fault.quantity == "beacons":
            belief = dataclasses.replace(belief, beacons=tuple((x + fault.magnitude, y, z)
                                                               for x, y, z in belief.beacons))
        else:  # start_position
            x, y, z = belief.start_position
            belief = dataclasses.replace(belief, start_position=(x + fault.magnitude, y, z))
        beliefs[fault.target] = belief
    return beliefs
