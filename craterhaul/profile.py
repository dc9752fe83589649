"""Mission profiles: one TOML file is one whole scenario.

Every section is a frozen dataclass whose fields carry their own limits; `load_profile` checks
every key, type and range before anything runs, and raises `ProfileError` with a one-line
message naming the key path, the value and what is allowed. Components receive the typed
`Profile`, never raw dictionaries.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ProfileError(ValueError):
    """A profile that cannot be run: the message is one line naming key, value and what is allowed."""


def param(default: Any = dataclasses.MISSING, *, doc: str = "", gt: float | None = None,
          ge: float | None = None, lt: float | None = None, le: float | None = None,
          choices: tuple[Any, ...] | None = None, length: int | None = None,
          factory: Any = None) -> Any:
    """A profile field with its limits; `length` fixes the size of a list field."""
    meta = {"doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices, "length": length}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _describe_limits(meta: dict[str, Any]) -> str:
    parts = []
    for key, sign in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
        if meta.get(key) is not None:
            parts.append(f"{sign} {meta[key]:g}")
    return " and ".join(parts)


def _check_number(path: str, value: Any, meta: dict[str, Any]) -> None:
    if not math.isfinite(value):
        raise ProfileError(f"{path} = {value!r}: must be a finite number")
    bad = ((meta.get("gt") is not None and not value > meta["gt"])
           or (meta.get("ge") is not None and not value >= meta["ge"])
           or (meta.get("lt") is not None and not value < meta["lt"])
           or (meta.get("le") is not None and not value <= meta["le"]))
    if bad:
        raise ProfileError(f"{path} = {value!r}: must be {_describe_limits(meta)}")


def _coerce(path: str, value: Any, kind: Any, meta: dict[str, Any]) -> Any:
    """Check `value` against the annotation `kind`, converting ints to floats where floats are asked."""
    origin = typing.get_origin(kind)
    if origin in (types.UnionType, typing.Union):
        options = typing.get_args(kind)
        if value is None and type(None) in options:
            return None
        kind = next(k for k in options if k is not type(None))
        origin = typing.get_origin(kind)
    if origin is list:
        (item_kind,) = typing.get_args(kind)
        if not isinstance(value, list):
            raise ProfileError(f"{path} = {value!r}: must be a list")
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ProfileError(f"{path} = {value!r}: must have {meta['length']} entries, not {len(value)}")
        item_meta = {**meta, "length": None}
        return [_coerce(f"{path}[{i}]", v, item_kind, item_meta) for i, v in enumerate(value)]
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ProfileError(f"{path} = {value!r}: must be a number")
        value = float(value)
        _check_number(path, value, meta)
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProfileError(f"{path} = {value!r}: must be an integer")
        _check_number(path, value, meta)
    elif kind is bool:
        if not isinstance(value, bool):
            raise ProfileError(f"{path} = {value!r}: must be true or false")
    elif kind is str:
        if not isinstance(value, str):
            raise ProfileError(f"{path} = {value!r}: must be a string")
    if meta.get("choices") is not None and value not in meta["choices"]:
        allowed = ", ".join(repr(c) for c in meta["choices"])
        raise ProfileError(f"{path} = {value!r}: must be one of {allowed}")
    return value


def build_section(cls: type, raw: Any, path: str) -> Any:
    """Build the dataclass `cls` from the table `raw`, rejecting unknown keys and bad values."""
    if not isinstance(raw, dict):
        raise ProfileError(f"{path} = {raw!r}: must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
    for key in raw:
        if key not in fields:
            allowed = ", ".join(sorted(fields))
            where = f"{path}.{key}" if path else f"[{key}]"
            raise ProfileError(f"{where}: unknown key (allowed: {allowed})")
    values = {}
    for name, f in fields.items():
        key_path = f"{path}.{name}" if path else name
        if name in raw:
            kind = hints[name]
            if dataclasses.is_dataclass(kind):
                values[name] = build_section(kind, raw[name], key_path)
            else:
                values[name] = _coerce(key_path, raw[name], kind, dict(f.metadata))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ProfileError(f"{key_path}: missing (required)")
    return cls(**values)


# --------------------------------------------------------------------------------------------
# Sections. Units are SI unless the key says otherwise (…_deg, …_um).


@dataclass(frozen=True)
class MissionSection:
    name: str = param("mission", doc="a name for logs and plots")
    seed: int = param(1, ge=0, doc="the one seed every random draw of the run derives from")
    time_limit_s: float = param(900.0, gt=0, doc="sim time after which the mission counts as failed")
    goal_tolerance_m: float = param(0.25, gt=0, doc="payload distance to goal that counts as arrived")


@dataclass(frozen=True)
class EnvironmentSection:
    gravity_m_s2: float = param(1.62, gt=0, le=30, doc="g: Earth 9.81, Moon 1.62, Mars 3.71")
    slope_deg: float = param(15.0, ge=0, lt=90, doc="theta, the plane's inclination")
    extent_x_m: list[float] = param(factory=lambda: [0.0, 10.0], length=2, doc="slope region across")
    extent_y_m: list[float] = param(factory=lambda: [0.0, 12.0], length=2, doc="slope region up-slope")


@dataclass(frozen=True)
class PayloadSection:
    mass_kg: float = param(10.0, gt=0, doc="M")
    inertia_kg_m2: float = param(5.0, gt=0, doc="I about the payload's normal axis")
    radius_m: float = param(1.0, gt=0, doc="rim radius; tether nodes lie on it")
    start: list[float] = param(factory=lambda: [3.0, 2.0, 0.0], length=3, doc="R_0 in the slope frame")
    goal: list[float] = param(factory=lambda: [3.1, 8.4, 0.0], length=3, doc="R_final")
    friction_n_s_m: float = param(20.0, ge=0, doc="mu_v of eq. 4, viscous drag of the sliding payload")
    torsion_stiffness_n_m_rad: float = param(2.0, ge=0, doc="k_r of eq. 1")
    torsion_damping_n_m_s_rad: float = param(10.0, ge=0, doc="c_r of eq. 1")


@dataclass(frozen=True)
class RobotsSection:
    count: int = param(3, ge=1, le=64, doc="N")
    mass_kg: float = param(1.0, gt=0, doc="m_r")
    radius_m: float = param(0.15, gt=0, doc="sphere radius (collision only; dynamics are point masses)")
    thrust_max_n: float = param(15.0, gt=0, doc="||T||_max of eq. 9")
    attach_angles_deg: list[float] = param(factory=lambda: [60.0, 90.0, 120.0],
                                           doc="rim node of each tether, angle from the payload's x axis")


@dataclass(frozen=True)
class TetherSection:
    stiffness_n_m: float = param(20.0, gt=0, doc="k_t of eq. 2")
    damping_n_s_m: float = param(4.0, ge=0, doc="c_t of eq. 2")
    rest_length_m: float = param(1.0, gt=0, doc="l_0 of eq. 2")


@dataclass(frozen=True)
class ContactSection:
    stiffness_n_m15: float = param(1.0e5, gt=0, doc="k_c of eq. 3, N/m^1.5")
    damping_n_s_m: float = param(40.0, ge=0, doc="c_c of eq. 3")


@dataclass(frozen=True)
class GripSection:
    capacity_n: float = param(40.0, gt=0, doc="f_load when no [surface] is given")
    sigmoid_k_per_n: float = param(15.0, gt=0, doc="k of eq. 8")
    anchor_stiffness_n_m: float = param(3000.0, gt=0, doc="stiffness of the engaged spines (tangential)")
    anchor_damping_n_s_m: float = param(60.0, ge=0, doc="damping of the engaged spines")
    actuation_time_s: float = param(0.1, ge=0, doc="time from grip command to spines engaged")
    release_time_s: float = param(0.05, ge=0, doc="time from release command to spines free")
    use_surface: bool = param(False, doc="draw each grip's capacity from the [surface] model")


@dataclass(frozen=True)
class SurfaceSection:
    rms_um: float = param(100.0, gt=0, doc="RMS roughness of the rock")
    correlation_length_um: float = param(100.0, gt=0, doc="correlation length; near rms_um, or no face is steep enough")
    material: str = param("basalt", doc="rock type, sets E and effective strength")
    tip_radius_um: float = param(25.0, gt=0, doc="r_s of the robot's spines")
    spines: int = param(40, ge=1, doc="s, spines per robot")
    friction: float = param(0.3, ge=0, doc="mu of eq. 5, spine-rock friction coefficient")
    load_angle_deg: float = param(0.0, gt=-90, lt=90,
                                  doc="psi_load of eq. 5: pull on a spine from the mean plane, + away")
    drag_um: float = param(1000.0, ge=0, doc="how far a spine drags along the pull to find a grip point")
    form: str = param("hertz", choices=("hertz", "paper"), doc="eq. 6 with the Hertz 9/2, or as printed")
    hold_threshold_n: float = param(1.0, ge=0, doc="f_load below this counts as a failed grip")
    seed: int = param(0, ge=0, doc="seed of the random surface (added to mission.seed)")


@dataclass(frozen=True)
class HopSection:
    step_m: float = param(0.3, gt=0, doc="payload advance per gait round")
    duration_s: float = param(1.5, gt=0, doc="tau of eq. 9")
    intervals: int = param(15, ge=4, le=400, doc="control intervals of the hop optimization")
    clearance_m: float = param(0.1, ge=0, doc="least apex height over the plane")
    solver: str = param("fatrop", choices=("fatrop", "ipopt"),
                        doc="eq. 9's NLP solver: fatrop (IPOPT as its fallback) or IPOPT alone")
    settle_s: float = param(1.0, ge=0, doc="wait after a grip before the next robot releases")
    max_attempts: int = param(4, ge=1, doc="grip attempts at one landing before SAFE")


@dataclass(frozen=True)
class SimulationSection:
    physics_rate_hz: float = param(1000.0, ge=100, le=100000, doc="fixed integrator step rate")
    fsw_rate_hz: float = param(50.0, gt=0, doc="flight software rate; must divide the physics rate")
    command_delay_frames: int = param(
        0, ge=0, le=4, doc="frames from the sensor frame a command answers to the frame it acts in: 0 acts "
        "at once (ArduPilot-style lockstep), 1 is logical execution time (a command computed from frame k acts "
        "over frame k+1, as on a robot whose outputs are written at the next tick); see docs/model.md")


@dataclass(frozen=True)
class SensorsSection:
    """Sensor models of the plant; rates are in hertz, noises are one standard deviation."""
    imu_noise_m_s2: float = param(0.02, ge=0, doc="accelerometer white noise per sample")
    imu_bias_m_s2: float = param(0.005, ge=0, doc="accelerometer bias, drawn once per robot and axis")
    beacon_rate_hz: float = param(10.0, gt=0, doc="ranging epochs to the rim beacons")
    beacon_noise_m: float = param(0.01, ge=0, doc="range noise")
    beacons: list[list[float]] = param(
        factory=lambda: [[-4.0, -4.0, 3.0], [14.0, -4.0, 3.0], [-4.0, 16.0, 3.0], [14.0, 16.0, 3.0]],
        doc="beacon positions [x, y, z] in the slope frame")
    load_cell_noise_n: float = param(0.05, ge=0, doc="spine load cell noise")
    tension_noise_n: float = param(0.05, ge=0, doc="tether load cell noise")
    payload_fix_rate_hz: float = param(5.0, gt=0, doc="camera fixes of the payload pose")
    payload_fix_noise_m: float = param(0.02, ge=0, doc="payload fix noise (and radians for phi)")


@dataclass(frozen=True)
class FaultsSection:
    """Faults the plant injects, each drawn from the mission seed."""
    grip_fail_probability: float = param(0.0, ge=0, le=1, doc="chance that an engage catches nothing")
    thrust_efficiency: float = param(1.0, gt=0, le=1, doc="fraction of commanded thrust delivered")


@dataclass(frozen=True)
class TerrainSection:
    """Terrain for the planner (section VIII). The plant's dynamics stay on the [environment] plane
    (docs/model.md): `plant_terrain_note` says so when a profile names another terrain."""
    # Not named `source`: build_section reserves that name (Profile.source) and skips it.
    model: str = param("plane", choices=("plane", "synthetic_crater", "file"),
                       doc="'plane' (from [environment]), 'synthetic_crater', or 'file'")
    file: str = param("", doc="height map or mesh (.npy, .npz, .tif, .obj, ascii .ply), relative to "
                              "the profile; model = 'file'")
    seed: int = param(0, ge=0, doc="seed of the synthetic terrain (added to mission.seed)")
    cell_size_m: float = param(0.05, gt=0, doc="grid cell: of the patch, of a .npy, of a mesh's raster")
    patch_center_m: list[float] = param(factory=lambda: [0.0, -300.0], length=2,
                                        doc="synthetic crater: patch centre in the crater frame; "
                                            "the patch's y axis points up-slope")
    patch_size_m: list[float] = param(factory=lambda: [16.0, 16.0], length=2,
                                      doc="synthetic crater: patch size")
    slope_limit_deg: float = param(35.0, gt=0, lt=90, doc="steeper cells are obstacles")
    max_step_m: float = param(0.3, gt=0, doc="a larger height change within one hop is an obstacle")
    step_span_m: float = param(0.5, gt=0, doc="the hop length over which the step is measured")
    footprint_m: float = param(0.3, gt=0, doc="the slope is averaged over this window (robot contact)")
    crater_diameter_m: float = param(750.0, gt=0, doc="rim-to-rim diameter (Victoria: about 750 m)")
    crater_depth_m: float = param(70.0, gt=0, doc="floor below the surrounding plain")
    rim_height_m: float = param(5.0, ge=0, doc="raised rim above the plain")
    wall_slope_deg: float = param(24.0, gt=0, lt=80, doc="steepest slope of the smooth wall")
    cliff_height_m: float = param(2.0, ge=0, doc="height of the terraced cliff bands")
    cliff_slope_deg: float = param(60.0, gt=0, lt=90, doc="slope of a cliff face")
    cliff_band_spacing_m: float = param(22.0, gt=0, doc="radial spacing of cliff bands")
    cliff_gap_length_m: float = param(14.0, gt=0, doc="along-rim length scale of cliffs and their breaches")
    ridge_amplitude_m: float = param(0.8, ge=0, doc="height of the radial ridges")
    ridge_wavelength_m: float = param(7.0, gt=0, doc="along-rim spacing of the ridges")
    boulder_density_per_m2: float = param(0.01, ge=0, doc="boulders per square metre of wall")
    boulder_max_radius_m: float = param(0.8, gt=0.15, doc="largest boulder radius")
    roughness_rms_m: float = param(0.01, ge=0, doc="RMS of the fine roughness (0.4-4 m wavelengths)")


@dataclass(frozen=True)
class PlannerSection:
    """OMPL planning of the team's hops. Owned by the planning work (issue 6)."""
    algorithm: str = param("BKPIECE1", doc="an OMPL geometric planner by name (paper: LBKPIECE1)")
    time_limit_s: float = param(5.0, gt=0, doc="planning time limit, over all payload re-plans")
    range_m: float = param(1.0, gt=0, doc="the planner's longest motion in the 2N-D team space")
    projection_cell_m: float = param(0.5, gt=0, doc="KPIECE cell size of the team-centroid projection")
    max_separation_m: float = param(2.5, gt=0, doc="p/2: consecutive robots stay within this distance")
    min_spacing_m: float = param(0.4, ge=0, doc="every pair of robots stays at least this far apart")
    max_hop_m: float = param(0.5, gt=0, doc="largest distance between a robot's landing points")
    payload_retries: int = param(3, ge=0, doc="re-plans with a payload-collision region blocked")
    simplify: bool = param(True, doc="shortcut the solution path (within the time limit)")
    payload_proxy: bool = param(True, doc="also keep the payload's down-slope rest point clear while "
                                          "planning (the lazy towed-payload check runs regardless)")
    start_m: list[list[float]] = param(factory=list, doc="each robot's [x, y] at the start; empty: "
                                                         "the formation above payload.start")
    goal_m: list[list[float]] = param(factory=list, doc="each robot's [x, y] at the goal; empty: "
                                                        "the formation above payload.goal")


@dataclass(frozen=True)
class OptimizerSection:
    """NSGA-II configuration design (issue 7); see docs/optimizer.md."""
    node_angle_deg: float = param(15.0, ge=5, le=180,
                                  doc="alpha: rim node spacing, m = 360 / alpha bits (must divide 360)")
    population: int = param(50, ge=4, doc="A, NSGA-II population")
    generations: int = param(21, ge=1, doc="generations")
    crossover_probability: float = param(0.8, ge=0, le=1, doc="[paper] chance a mating pair is crossed")
    mutation_probability: float = param(0.2, ge=0, le=1,
                                        doc="[paper] chance an offspring is mutated (pymoo prob)")
    mutation_bit_probability: float = param(0.0, ge=0, le=1,
                                            doc="chance each bit of a mutated offspring flips (pymoo "
                                                "prob_var); 0: 1/m, one flip on average")
    sampling: str = param("uniform_count", choices=("uniform_count", "uniform_bits"),
                          doc="initial population: robot count uniform in 1..max_robots, or every bit 50%")
    max_robots: int = param(64, ge=1, le=64, doc="more robots than this is infeasible (not simulated)")
    weights: list[float] = param(factory=lambda: [0.6, 0.2, 0.2], length=3,
                                 doc="alpha_1..3 of eq. 11 for distance, theta_max, theta_mean")
    angle_scale_deg: float = param(90.0, gt=0, le=180,
                                   doc="theta at which a normalised angle objective reaches 0")
    fuel_budget_n_s: float = param(150.0, gt=0,
                                   doc="impulse integral |T| dt (N s) a team may spend; f1 is the "
                                       "distance it buys")
    time_limit_s: float = param(120.0, gt=0, doc="sim time after which a fitness climb stops")
    physics_substeps: int = param(4, ge=1, le=100,
                                  doc="physics steps unrolled in the fitness climb's native step (fewer "
                                      "compile faster; a frame repeats it)")
    workers: int = param(2, ge=1, le=64, doc="processes sharing the fitness simulations")
    seed_offset: int = param(0, ge=0, doc="NSGA-II seed = mission.seed + seed_offset")


@dataclass(frozen=True)
class MavlinkSection:
    """Commanding over MAVLink 2 in the SIL (issue 5); see docs/mavlink.md."""
    key_file: str = param("", doc="32-byte signing key file (craterhaul gcs keygen), relative to the profile; "
                                  "empty: unsigned, with a warning")
    ground_system_id: int = param(255, ge=1, le=255, doc="MAVLink system id of the ground station")
    upload_plan: bool = param(False, doc="the ground plans ([planner]) before the start, uploads each robot's "
                                         "landings as a mission and sends RUN_PLAN")
    heartbeat_hz: float = param(1.0, gt=0, le=1000, doc="HEARTBEAT rate (sim time)")
    sys_status_hz: float = param(1.0, ge=0, le=1000, doc="SYS_STATUS rate; 0 off")
    local_position_hz: float = param(10.0, ge=0, le=1000, doc="LOCAL_POSITION_NED rate; 0 off")
    grip_state_hz: float = param(5.0, ge=0, le=1000, doc="GRIP_STATE rate; 0 off")
    tether_state_hz: float = param(5.0, ge=0, le=1000, doc="TETHER_STATE rate; 0 off")
    hop_progress_hz: float = param(2.0, ge=0, le=1000, doc="HOP_PROGRESS rate; 0 off")
    payload_estimate_hz: float = param(5.0, ge=0, le=1000, doc="PAYLOAD_ESTIMATE rate; 0 off")


@dataclass(frozen=True)
class Profile:
    mission: MissionSection = param(factory=MissionSection)
    environment: EnvironmentSection = param(factory=EnvironmentSection)
    payload: PayloadSection = param(factory=PayloadSection)
    robots: RobotsSection = param(factory=RobotsSection)
    tether: TetherSection = param(factory=TetherSection)
    contact: ContactSection = param(factory=ContactSection)
    grip: GripSection = param(factory=GripSection)
    surface: SurfaceSection = param(factory=SurfaceSection)
    hop: HopSection = param(factory=HopSection)
    simulation: SimulationSection = param(factory=SimulationSection)
    sensors: SensorsSection = param(factory=SensorsSection)
    faults: FaultsSection = param(factory=FaultsSection)
    terrain: TerrainSection = param(factory=TerrainSection)
    planner: PlannerSection = param(factory=PlannerSection)
    optimizer: OptimizerSection = param(factory=OptimizerSection)
    mavlink: MavlinkSection = param(factory=MavlinkSection)
    source: str = param("<defaults>", doc="where the profile was read from")

    def key_file_path(self) -> Path:
        """Where `mavlink.key_file` is: a relative path is taken from the profile's own directory."""
        path = Path(self.mavlink.key_file).expanduser()
        if not path.is_absolute() and self.source not in ("", "<defaults>", "<dict>"):
            path = Path(self.source).resolve().parent / path
        return path


def _check_whole(profile: Profile) -> None:
    """Checks that span sections."""
    env, payload, robots = profile.environment, profile.payload, profile.robots
    if len(robots.attach_angles_deg) != robots.count:
        raise ProfileError(
            f"robots.attach_angles_deg = {robots.attach_angles_deg!r}: has {len(robots.attach_angles_deg)} "
            f"tether nodes but robots.count = {robots.count}")
    for key in ("extent_x_m", "extent_y_m"):
        low, high = getattr(env, key)
        if not low < high:
            raise ProfileError(f"environment.{key} = {[low, high]!r}: the first bound must be below the second")
    for key in ("start", "goal"):
        x, y, _ = getattr(payload, key)
        (x0, x1), (y0, y1) = env.extent_x_m, env.extent_y_m
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise ProfileError(f"payload.{key} = {getattr(payload, key)!r}: outside the slope's extent "
                               f"x in [{x0:g}, {x1:g}], y in [{y0:g}, {y1:g}]")
    for i, beacon in enumerate(profile.sensors.beacons):
        if len(beacon) != 3:
            raise ProfileError(f"sensors.beacons[{i}] = {beacon!r}: must be [x, y, z]")
    if len(profile.sensors.beacons) < 3:
        raise ProfileError(f"sensors.beacons = {profile.sensors.beacons!r}: need at least 3 beacons for a fix")
    sim = profile.simulation
    ratio = sim.physics_rate_hz / sim.fsw_rate_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ProfileError(f"simulation.fsw_rate_hz = {sim.fsw_rate_hz!r}: must divide "
                           f"simulation.physics_rate_hz = {sim.physics_rate_hz!r} into whole steps")


def profile_from_dict(raw: dict[str, Any], source: str = "<dict>") -> Profile:
    """Validate a parsed TOML table into a `Profile`."""
    raw = {k: v for k, v in raw.items() if k != "source"}
    profile = build_section(Profile, raw, "")
    profile = dataclasses.replace(profile, source=source)
    _check_whole(profile)
    return profile


def plant_terrain_note(profile: Profile) -> str | None:
    """The line a mission run prints when the profile's terrain is not the plane the plant simulates."""
    if profile.terrain.model == "plane":
        return None
    return (f"note: the plant simulates the [environment] plane ({profile.environment.slope_deg:g} deg), not "
            f"terrain.model = {profile.terrain.model!r}: its obstacles are the planner's (craterhaul plan, "
            "[mavlink] upload_plan), and a climb without a plan goes straight through them")


def load_profile(path: str | Path) -> Profile:
    """Read and validate a mission profile; every problem is a `ProfileError` with one line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such profile file") from None
    except OSError as error:
        raise ProfileError(f"{path}: cannot read ({error.strerror})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ProfileError(f"{path}: not valid TOML ({error})") from None
    if not raw:  # a blank file named by mistake would otherwise run a whole mission on the defaults
        raise ProfileError(f"{path}: an empty profile (no tables); mission_profiles/ holds whole scenarios")
    return profile_from_dict(raw, source=str(path))


def profile_to_dict(profile: Profile) -> dict[str, Any]:
    """The profile as plain tables, ready to write back as TOML or JSON."""
    data = dataclasses.asdict(profile)
    data.pop("source", None)
    return data


def dump_toml(data: dict[str, Any]) -> str:
    """Write nested tables of numbers, strings, booleans and lists as TOML (enough for profiles)."""
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {v!r} as TOML")

    lines: list[str] = []
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    for k, v in scalars.items():
        lines.append(f"{k} = {value(v)}")
    for name, table in data.items():
        if isinstance(table, dict):
            lines.append(f"\n[{name}]")
            lines.extend(f"{k} = {value(v)}" for k, v in table.items() if v is not None)
    return "\n".join(lines).lstrip("\n") + "\n"
