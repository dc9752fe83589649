"""Mission profiles: one TOML file is one whole scenario.

Every section is a frozen dataclass whose fields carry their own limits; `load_profile` checks
every key, type and range before anything runs, and raises `ProfileError` with a one-line
message naming the key path, the value and what is allowed. Components receive the typed
`Profile`, never raw dictionaries.
"""

from __future__ import annotations

import codecs
import dataclasses
import functools
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from craterhaul.faults import EVERY_PEER, KIND_NAMES, KINDS, LINK_KINDS, MISMATCH_QUANTITIES, FaultKind


class ProfileError(ValueError):
    """A profile that cannot be run: the message is one line naming key, value and what is allowed."""


# Limits of the file itself: a profile is a few kB of UTF-8 TOML; anything far larger is not one.
MAX_PROFILE_BYTES = 256 * 1024
MAX_STRING_CHARS = 1024
# The sections that shape a mission run: a profile file giving any table but [surface] must give all of
# these, every key (a file cut mid-way would otherwise run with the rest silently defaulted).
MISSION_SECTIONS = ("mission", "environment", "payload", "robots", "tether", "contact", "grip", "hop", "simulation")
# Physics steps the plant unrolls per flight-software frame into native code: more is a build that
# takes minutes and gigabytes (issue 17).
MAX_PHYSICS_STEPS_PER_FRAME = 100
# Explicit integration resolves an oscillation of angular frequency omega with steps dt while
# omega dt stays well below its limit 2; a damper c on a mass m needs c dt / m well below 2 too.
MAX_OMEGA_DT = 0.5
MAX_DAMPING_DT = 0.5
# A landing presses a robot about this far into the regolith: the Hertz contact's stiffness there
# (dF/d delta = 1.5 k_c sqrt(delta)) is what the step has to resolve.
LANDING_PENETRATION_M = 0.01
MAX_TERRAIN_CELLS_PER_SIDE = 4096
MAX_BOULDERS = 100_000


def param(default: Any = dataclasses.MISSING, *, doc: str = "", gt: float | None = None,
          ge: float | None = None, lt: float | None = None, le: float | None = None,
          choices: tuple[Any, ...] | None = None, length: int | None = None,
          factory: Any = None) -> Any:
    """A profile field with its limits; `length` fixes the size of a list field."""
    meta = {"doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices, "length": length}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def shown(value: Any) -> str:
    """`repr(value)` for a message: one line, and short even for a 400-digit integer or a long list."""
    if isinstance(value, int) and not isinstance(value, bool):
        digits = str(abs(value))
        if len(digits) > 20:
            return f"{'-' if value < 0 else ''}{digits[:4]}...{digits[-2:]} (an integer of {len(digits)} digits)"
    text = repr(value)
    if len(text) > 80:
        size = f", {len(value)} entries" if isinstance(value, list) else f", {len(value)} characters" \
            if isinstance(value, str) else ""
        text = f"{text[:60]}...({type(value).__name__}{size})"
    return text


def _limit_text(limit: float) -> str:
    return str(limit) if isinstance(limit, int) else f"{limit:g}"


def _describe_limits(meta: dict[str, Any]) -> str:
    parts = []
    for key, sign in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
        if meta.get(key) is not None:
            parts.append(f"{sign} {_limit_text(meta[key])}")
    return " and ".join(parts)


def _check_number(path: str, value: Any, meta: dict[str, Any]) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ProfileError(f"{path} = {value!r}: must be a finite number {_describe_limits(meta)}".rstrip())
    bad = ((meta.get("gt") is not None and not value > meta["gt"])
           or (meta.get("ge") is not None and not value >= meta["ge"])
           or (meta.get("lt") is not None and not value < meta["lt"])
           or (meta.get("le") is not None and not value <= meta["le"]))
    if bad:
        raise ProfileError(f"{path} = {shown(value)}: must be {_describe_limits(meta)}")


def _check_string(path: str, value: str) -> None:
    if len(value) > MAX_STRING_CHARS:
        raise ProfileError(f"{path} = {shown(value)}: must be at most {MAX_STRING_CHARS} characters")
    if any(ord(c) < 32 or ord(c) == 127 for c in value):
        raise ProfileError(f"{path} = {shown(value)}: must not hold control characters (newlines, tabs, NUL)")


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
            if path == "faults" and isinstance(value, dict):
                raise ProfileError("[faults]: a table; faults are now [[faults]] entries, each with kind, target, "
                                   "start_s, duration_s, magnitude (docs/faults.md)")
            raise ProfileError(f"{path} = {shown(value)}: must be a list")
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ProfileError(f"{path} = {shown(value)}: must have {meta['length']} entries, not {len(value)}")
        item_meta = {**meta, "length": None}
        if dataclasses.is_dataclass(item_kind):  # an array of tables ([[faults]])
            return FaultList(build_section(item_kind, v, f"{path}[{i}]") for i, v in enumerate(value))
        return [_coerce(f"{path}[{i}]", v, item_kind, item_meta) for i, v in enumerate(value)]
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ProfileError(f"{path} = {shown(value)}: must be a number")
        try:
            value = float(value)
        except OverflowError:  # an integer past 1.8e308: refused by its limits, named as written
            _check_number(path, value, meta)
            raise ProfileError(f"{path} = {shown(value)}: must be a number within +-1.8e308") from None
        _check_number(path, value, meta)
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProfileError(f"{path} = {shown(value)}: must be an integer")
        _check_number(path, value, meta)
    elif kind is bool:
        if not isinstance(value, bool):
            raise ProfileError(f"{path} = {shown(value)}: must be true or false")
    elif kind is str:
        if not isinstance(value, str):
            raise ProfileError(f"{path} = {shown(value)}: must be a string")
        _check_string(path, value)
    if meta.get("choices") is not None and value not in meta["choices"]:
        allowed = ", ".join(repr(c) for c in meta["choices"])
        raise ProfileError(f"{path} = {shown(value)}: must be one of {allowed}")
    return value


@functools.cache
def _section_fields(cls: type) -> tuple[dict[str, Any], dict[str, dataclasses.Field]]:
    """A section's type hints and fields by name (resolving the hints is slow; profiles are loaded often)."""
    return typing.get_type_hints(cls), {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}


def build_section(cls: type, raw: Any, path: str) -> Any:
    """Build the dataclass `cls` from the table `raw`, rejecting unknown keys and bad values."""
    if not isinstance(raw, dict):
        raise ProfileError(f"{path} = {shown(raw)}: must be a table")
    hints, fields = _section_fields(cls)
    for key in raw:
        if key not in fields:
            allowed = ", ".join(sorted(fields))
            where = f"{path}.{key}" if path else f"[{key}]"
            raise ProfileError(f"{shown_key(where)}: unknown key (allowed: {allowed})")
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


def shown_key(key: str) -> str:
    """A key from the file, for a message: printable and short (a key may be any quoted string)."""
    text = key if key.isprintable() else repr(key)
    return text if len(text) <= 80 else text[:60] + "..."


# --------------------------------------------------------------------------------------------
# Sections. Units are SI unless the key says otherwise (…_deg, …_um).


@dataclass(frozen=True)
class MissionSection:
    name: str = param("mission", doc="a name for logs and plots")
    seed: int = param(1, ge=0, le=2**32 - 1, doc="the one seed every random draw of the run derives from "
                                                "(32 bits: numpy and the surface model take it)")
    time_limit_s: float = param(900.0, gt=0, le=7200, doc="s, sim time after which the mission counts as failed; "
                                "at most 2 h (a run is about ten times faster than real time)")
    goal_tolerance_m: float = param(0.25, gt=0, le=10, doc="m, payload distance to goal that counts as arrived")


@dataclass(frozen=True)
class EnvironmentSection:
    gravity_m_s2: float = param(1.62, ge=0.1, le=30, doc="g, m/s^2: Earth 9.81, Moon 1.62, Mars 3.71, Ceres 0.28; "
                                                     "Jupiter's 24.8 is the most a body has")
    slope_deg: float = param(15.0, ge=0, lt=90, doc="theta, deg, the plane's inclination (90 is a wall)")
    extent_x_m: list[float] = param(factory=lambda: [0.0, 10.0], length=2, ge=-1e4, le=1e4,
                                   doc="m, slope region across; within 10 km of the origin (a crater wall)")
    extent_y_m: list[float] = param(factory=lambda: [0.0, 12.0], length=2, ge=-1e4, le=1e4,
                                   doc="m, slope region up-slope; within 10 km of the origin")


@dataclass(frozen=True)
class PayloadSection:
    mass_kg: float = param(10.0, gt=0, le=1e4, doc="M, kg; up to 10 t (a lander); the light end is set by the "
                                                   "integrator step (see docs/profile.md)")
    inertia_kg_m2: float = param(5.0, gt=0, le=1e5, doc="I, kg m^2, about the payload's normal axis")
    radius_m: float = param(1.0, ge=0.05, le=10, doc="m, rim radius; tether nodes lie on it")
    start: list[float] = param(factory=lambda: [3.0, 2.0, 0.0], length=3, ge=-1e4, le=1e4,
                               doc="R_0, m, in the slope frame: inside the extent, z on the plane (|z| <= 0.1)")
    goal: list[float] = param(factory=lambda: [3.1, 8.4, 0.0], length=3, ge=-1e4, le=1e4,
                              doc="R_final, m: inside the extent, z on the plane (|z| <= 0.1)")
    friction_n_s_m: float = param(20.0, ge=0, le=1e4, doc="mu_v of eq. 4, N s/m, viscous drag of the sliding "
                                                               "payload")
    torsion_stiffness_n_m_rad: float = param(2.0, ge=0, le=1e4, doc="k_r of eq. 1, N m/rad")
    torsion_damping_n_m_s_rad: float = param(10.0, ge=0, le=1e4, doc="c_r of eq. 1, N m s/rad")


@dataclass(frozen=True)
class RobotsSection:
    count: int = param(3, ge=1, le=64, doc="N, robots in the team (each adds a copy of the robot to the native step)")
    mass_kg: float = param(1.0, gt=0, le=1000, doc="m_r, kg; the light end is set by the integrator step "
                                                   "(docs/profile.md)")
    radius_m: float = param(0.15, ge=0.01, le=2, doc="m, sphere radius (collision only; dynamics are point "
                                                      "masses)")
    thrust_max_n: float = param(15.0, gt=0, le=1e4, doc="||T||_max of eq. 9, N: above the robot's weight "
                                                         "m_r g (else it cannot hop), at most 10 kN")
    attach_angles_deg: list[float] = param(factory=lambda: [60.0, 90.0, 120.0],
                                           ge=-360, le=360,
                                           doc="deg, rim node of each tether, angle from the payload's x "
                                               "axis; one per robot")


@dataclass(frozen=True)
class TetherSection:
    stiffness_n_m: float = param(20.0, ge=0.1, le=1e5, doc="k_t of eq. 2, N/m; the team holds the payload "
                                                            "at a stretch of at most 5 l_0, and the stiff end is "
                                                            "set by the integrator step (docs/profile.md)")
    damping_n_s_m: float = param(4.0, ge=0, le=1e4, doc="c_t of eq. 2, N s/m")
    rest_length_m: float = param(1.0, ge=0.05, le=50, doc="l_0 of eq. 2, m")


@dataclass(frozen=True)
class ContactSection:
    stiffness_n_m15: float = param(1.0e5, ge=1e3, le=1e9, doc="k_c of eq. 3, N/m^1.5: from loose regolith (a 1 kg "
                                                                "robot sinks 1 cm at 1e3) to rock")
    damping_n_s_m: float = param(40.0, ge=0, le=1e4, doc="c_c of eq. 3, N s/m")


@dataclass(frozen=True)
class GripSection:
    capacity_n: float = param(40.0, gt=0, le=1e4, doc="f_load, N, when [grip] use_surface is false")
    sigmoid_k_per_n: float = param(15.0, gt=0, le=1e4, doc="k of eq. 8, 1/N")
    anchor_stiffness_n_m: float = param(3000.0, gt=0, le=1e7, doc="N/m, stiffness of the engaged spines "
                                                                   "(tangential); the stiff end is set by the "
                                                                   "integrator step")
    anchor_damping_n_s_m: float = param(60.0, ge=0, le=1e5, doc="N s/m, damping of the engaged spines")
    actuation_time_s: float = param(0.1, ge=0, le=10, doc="s, time from grip command to spines engaged")
    release_time_s: float = param(0.05, ge=0, le=10, doc="s, time from release command to spines free")
    use_surface: bool = param(False, doc="draw each grip's capacity from the [surface] model")


@dataclass(frozen=True)
class SurfaceSection:
    rms_um: float = param(100.0, ge=0.01, le=1e4, doc="um, RMS roughness of the rock: from polished (10 nm) to "
                                                         "1 cm")
    correlation_length_um: float = param(100.0, ge=0.1, le=1e5,
                                         doc="um, correlation length; near rms_um, or no face is steep enough")
    material: str = param("basalt", doc="rock type, sets E and effective strength")
    tip_radius_um: float = param(25.0, ge=0.1, le=1e4, doc="r_s, um, of the robot's spines (100 nm: a sharp "
                                                              "needle)")
    spines: int = param(40, ge=1, le=10_000, doc="s, spines per robot")
    friction: float = param(0.3, ge=0, le=5, doc="mu of eq. 5, spine-rock friction coefficient")
    load_angle_deg: float = param(0.0, gt=-90, lt=90,
                                  doc="psi_load of eq. 5, deg: pull on a spine from the mean plane, + away")
    drag_um: float = param(1000.0, ge=0, le=1e5, doc="um, how far a spine drags along the pull to find a grip "
                                                      "point (at most 10 cm)")
    form: str = param("hertz", choices=("hertz", "paper"), doc="eq. 6 with the Hertz 9/2, or as printed")
    hold_threshold_n: float = param(1.0, ge=0, le=1e4, doc="N, f_load below this counts as a failed grip")
    seed: int = param(0, ge=0, le=2**32 - 1, doc="seed of the random surface (added to mission.seed)")


@dataclass(frozen=True)
class HopSection:
    step_m: float = param(0.3, ge=0.01, le=5, doc="m, payload advance per gait round")
    duration_s: float = param(1.5, ge=0.1, le=30, doc="tau of eq. 9, s; each of its intervals lasts at least one "
                                                      "flight-software frame")
    intervals: int = param(15, ge=4, le=400, doc="control intervals of the hop optimization (its NLP grows with them)")
    clearance_m: float = param(0.1, ge=0, le=5, doc="m, least apex height over the plane")
    solver: str = param("fatrop", choices=("fatrop", "ipopt"),
                        doc="eq. 9's NLP solver: fatrop (IPOPT as its fallback) or IPOPT alone")
    settle_s: float = param(1.0, ge=0, le=30, doc="s, wait after a grip before the next robot releases "
                                                   "(MAVLink HOP_SETTLE_S allows 0-30)")
    max_attempts: int = param(4, ge=1, le=20, doc="grip attempts at one landing, and landings in a row missed by "
                                                     "over 1 m, before SAFE (HOP_ATTEMPTS: 1-20)")


@dataclass(frozen=True)
class SimulationSection:
    physics_rate_hz: float = param(1000.0, ge=100, le=20000,
                                   doc="Hz, fixed integrator step rate; a whole multiple of fsw_rate_hz, "
                                       f"at most {MAX_PHYSICS_STEPS_PER_FRAME} steps a frame")
    fsw_rate_hz: float = param(50.0, ge=1, le=1000, doc="Hz, flight software rate; must divide the physics rate")
    command_delay_frames: int = param(
        0, ge=0, le=4, doc="frames from the sensor frame a command answers to the frame it acts in: 0 acts "
        "at once (ArduPilot-style lockstep), 1 is logical execution time (a command computed from frame k acts "
        "over frame k+1, as on a robot whose outputs are written at the next tick); see docs/model.md")


@dataclass(frozen=True)
class SensorsSection:
    """Sensor models of the plant; rates are in hertz, noises are one standard deviation."""
    imu_noise_m_s2: float = param(0.02, ge=0, le=10, doc="m/s^2, accelerometer white noise per sample")
    imu_bias_m_s2: float = param(0.005, ge=0, le=1, doc="m/s^2, accelerometer bias, drawn once per robot and axis")
    beacon_rate_hz: float = param(10.0, ge=0.1, le=1000, doc="Hz, ranging epochs to the rim beacons; at most "
                                                              "simulation.fsw_rate_hz (one a frame)")
    beacon_noise_m: float = param(0.01, ge=0, le=10, doc="m, range noise")
    beacons: list[list[float]] = param(
        factory=lambda: [[-4.0, -4.0, 3.0], [14.0, -4.0, 3.0], [-4.0, 16.0, 3.0], [14.0, 16.0, 3.0]],
        ge=-1e5, le=1e5, doc="m, 3 to 16 beacon positions [x, y, z] in the slope frame, spanning the plane "
                                             "(not on one line, 0.5 m apart); the payload's start and goal within "
                                             "their x-y bounding box")
    load_cell_noise_n: float = param(0.05, ge=0, le=100, doc="N, spine load cell noise")
    tension_noise_n: float = param(0.05, ge=0, le=100, doc="N, tether load cell noise")
    payload_fix_rate_hz: float = param(5.0, ge=0.1, le=1000, doc="Hz, camera fixes of the payload pose; at most "
                                                                  "simulation.fsw_rate_hz")
    payload_fix_noise_m: float = param(0.02, ge=0, le=10, doc="m, payload fix noise (and radians for phi)")


@dataclass(frozen=True)
class Fault:
    """One `[[faults]]` entry: a fault the run applies at its sim time (docs/faults.md, craterhaul.faults)."""
    kind: str = param(choices=KIND_NAMES, doc="what goes wrong (docs/faults.md lists the kinds)")
    target: int = param(0, ge=0, le=63, doc="the robot it strikes (below robots.count); for a link, one end")
    peer: int = param(EVERY_PEER, ge=-1, le=63, doc="a link's other end, a robot; -1: every other robot")
    start_s: float = param(0.0, ge=0, le=7200, doc="s of sim time it starts (a model mismatch: from the start)")
    duration_s: float = param(0.0, ge=0, le=7200, doc="s of sim time it lasts; 0: to the end (a kill always)")
    magnitude: float = param(0.0, ge=0, le=1e6, doc="in the kind's unit (docs/faults.md), e.g. thruster_weak "
                                                   "0.5: half the thrust")
    quantity: str = param("payload_mass", choices=MISMATCH_QUANTITIES,
                          doc="model_mismatch only: what the flight software believes wrong")


class FaultList(list):
    """The profile's `[[faults]]`, a list of `Fault` (applied per robot and sim time: docs/faults.md)."""


@dataclass(frozen=True)
class CampaignSection:
    """Ranges `craterhaul campaign` draws each run's variation from (issue 16); see docs/campaign.md.
    A [low, high] pair is drawn uniformly, both ends included."""
    seed: int = param(0, ge=0, le=2**32 - 1, doc="seed of the campaign's own draws (0: mission.seed); --seed "
                                                 "overrides it")
    seeds: list[int] = param(factory=lambda: [1, 1_000_000], length=2, ge=0, le=2**32 - 1,
                             doc="[low, high] of each run's mission.seed")
    fault_kinds: list[str] = param(factory=lambda: ["none", *KIND_NAMES],
                                   doc="kinds each fault is drawn from, uniformly ('none': no fault; default: "
                                       "'none' and every kind of docs/faults.md)")
    faults_per_run: int = param(1, ge=0, le=8, doc="faults drawn for each run")
    targets: list[int] = param(factory=list, ge=0, le=63, doc="robots a fault may strike (each below "
                                                               "robots.count); empty: every robot")
    start_s: list[float] = param(factory=lambda: [20.0, 150.0], length=2, ge=0, le=7200,
                                 doc="s of sim time, [low, high] of a fault's start")
    duration_s: list[float] = param(factory=lambda: [1.0, 5.0], length=2, ge=0, le=7200,
                                    doc="s of sim time, [low, high] of a fault's duration")
    magnitude: list[float] = param(factory=lambda: [0.1, 0.5], length=2, ge=0, le=1e6,
                                   doc="[low, high] of a fault's magnitude, in its kind's unit (docs/campaign.md)")
    sensor_noise_scale: list[float] = param(factory=lambda: [1.0, 1.0], length=2, ge=0, le=100,
                                            doc="[low, high] of one factor on every [sensors] noise of a run")
    time_limit_s: float = param(0.0, ge=0, le=7200, doc="s of sim time a run may last (0: mission.time_limit_s)")
    wall_limit_s: float = param(600.0, ge=1, le=86400, doc="s of wall time a --sil run may last: stopped "
                                                            "then, killed 10 s later")


@dataclass(frozen=True)
class TerrainSection:
    """The one terrain of the mission (craterhaul.terrain.terrain_from_profile): the plant's contact, the planner's
    obstacles (section VIII). Given in a map frame with +y up-slope, it is used as relief over the mean plane of
    [environment] slope_deg (the slope frame; docs/model.md, "Terrain")."""
    # Not named `source`: build_section reserves that name (Profile.source) and skips it.
    model: str = param("plane", choices=("plane", "synthetic_crater", "file"),
                       doc="'plane' (from [environment]), 'synthetic_crater', or 'file'")
    file: str = param("", doc="height map or mesh (.npy, .npz, GeoTIFF .tif/.tiff, .obj, ascii .ply), map frame "
                              "(z up, +y up-slope), relative to the profile; model = 'file'")
    seed: int = param(0, ge=0, le=2**32 - 1, doc="seed of the synthetic terrain (added to mission.seed)")
    cell_size_m: float = param(0.05, ge=0.001, le=100, doc="m, grid cell: of the patch, of a .npy, of a mesh's "
                                                              "raster (a .npz's or GeoTIFF's own cells win, "
                                                              "resampled square); at most "
                                                              f"{MAX_TERRAIN_CELLS_PER_SIDE} a side")
    patch_center_m: list[float] = param(factory=lambda: [0.0, -300.0], length=2, ge=-1e5, le=1e5,
                                        doc="m, synthetic crater: patch centre in the crater frame; "
                                            "the patch's y axis points up-slope")
    patch_size_m: list[float] = param(factory=lambda: [16.0, 16.0], length=2, ge=1, le=1e4,
                                      doc="m, synthetic crater: patch size along the mean plane (the slope "
                                          "frame, through the wall at the patch centre)")
    slope_limit_deg: float = param(35.0, gt=0, lt=90, doc="deg, steeper cells are obstacles")
    max_step_m: float = param(0.3, gt=0, le=100, doc="m, a larger height change within one hop is an obstacle")
    step_span_m: float = param(0.5, gt=0, le=100, doc="m, the hop length over which the step is measured")
    footprint_m: float = param(0.3, gt=0, le=100, doc="m, the slope is averaged over this window (robot contact)")
    crater_diameter_m: float = param(750.0, ge=10, le=1e6, doc="m, rim-to-rim diameter (Victoria: about 750 m)")
    crater_depth_m: float = param(70.0, gt=0, le=1e4, doc="m, floor below the surrounding plain")
    rim_height_m: float = param(5.0, ge=0, le=1e3, doc="m, raised rim above the plain")
    wall_slope_deg: float = param(24.0, gt=0, lt=80, doc="deg, steepest slope of the smooth wall")
    cliff_height_m: float = param(2.0, ge=0, le=100, doc="m, height of the terraced cliff bands")
    cliff_slope_deg: float = param(60.0, gt=0, lt=90, doc="deg, slope of a cliff face")
    cliff_band_spacing_m: float = param(22.0, ge=0.5, le=1e5, doc="m, radial spacing of cliff bands")
    cliff_gap_length_m: float = param(14.0, ge=0.5, le=1e5,
                                      doc="m, along-rim length scale of cliffs and their breaches")
    ridge_amplitude_m: float = param(0.8, ge=0, le=100, doc="m, height of the radial ridges")
    ridge_wavelength_m: float = param(7.0, ge=0.5, le=1e5, doc="m, along-rim spacing of the ridges")
    boulder_density_per_m2: float = param(0.01, ge=0, le=10, doc="boulders per square metre of wall; "
                                                                 f"at most {MAX_BOULDERS} in the patch")
    boulder_max_radius_m: float = param(0.8, gt=0.15, le=50, doc="m, largest boulder radius")
    roughness_rms_m: float = param(0.01, ge=0, le=10, doc="m, RMS of the fine roughness (0.4-4 m wavelengths)")


@dataclass(frozen=True)
class PlannerSection:
    """OMPL planning of the team's hops. Owned by the planning work (issue 6)."""
    algorithm: str = param("BKPIECE1", doc="an OMPL geometric planner by name (paper: LBKPIECE1)")
    time_limit_s: float = param(60.0, gt=0, le=3600, doc="s of wall time, a guard only (planner.search_budget "
                                "decides what is found): a search still running then ends, over all re-plans")
    search_budget: int = param(2_500_000, ge=1, le=10_000_000_000,
                               doc="steps of search over all payload re-plans (a planner iteration or simplifier "
                                   "pass 1, a validity check 4; docs/planning.md): decides what is found, the same "
                                   "on any machine")
    range_m: float = param(1.0, gt=0, le=1e3, doc="m, the planner's longest motion in the 2N-D team space")
    projection_cell_m: float = param(0.5, ge=0.01, le=1e3, doc="m, KPIECE cell size of the team-centroid projection")
    max_separation_m: float = param(2.5, gt=0, le=1e3, doc="m, p/2: consecutive robots stay within this distance")
    min_spacing_m: float = param(0.4, ge=0, le=1e3, doc="m, every pair of robots stays at least this far apart")
    max_hop_m: float = param(0.5, gt=0, le=1e3, doc="m, largest distance between a robot's landing points")
    payload_retries: int = param(3, ge=0, le=100, doc="re-plans with a payload-collision region blocked")
    seed: int = param(0, ge=0, le=2**32 - 1, doc="seed of the search's random sampling (0: mission.seed, which "
                                                  "also draws the synthetic terrain and the noise: this varies "
                                                  "the search alone)")
    simplify: bool = param(True, doc="shortcut the solution path (within the time limit)")
    payload_proxy: bool = param(True, doc="also keep the payload's down-slope rest point clear while "
                                          "planning (the lazy towed-payload check runs regardless)")
    start_m: list[list[float]] = param(factory=list, ge=-1e4, le=1e4,
                                       doc="m, each robot's [x, y] at the start (one per robot); empty: "
                                           "the formation above payload.start")
    goal_m: list[list[float]] = param(factory=list, ge=-1e4, le=1e4,
                                      doc="m, each robot's [x, y] at the goal (one per robot); empty: "
                                          "the formation above payload.goal")


@dataclass(frozen=True)
class OptimizerSection:
    """NSGA-II configuration design (issue 7); see docs/optimizer.md."""
    node_angle_deg: float = param(15.0, ge=5, le=180,
                                  doc="alpha, deg: rim node spacing, m = 360 / alpha bits (must divide 360)")
    population: int = param(50, ge=4, le=10_000, doc="A, NSGA-II population")
    generations: int = param(21, ge=1, le=10_000, doc="generations")
    crossover_probability: float = param(0.8, ge=0, le=1, doc="[paper] chance a mating pair is crossed")
    mutation_probability: float = param(0.2, ge=0, le=1,
                                        doc="[paper] chance an offspring is mutated (pymoo prob)")
    mutation_bit_probability: float = param(0.0, ge=0, le=1,
                                            doc="chance each bit of a mutated offspring flips (pymoo "
                                                "prob_var); 0: 1/m, one flip on average")
    sampling: str = param("uniform_count", choices=("uniform_count", "uniform_bits"),
                          doc="initial population: robot count uniform in 1..max_robots, or every bit 50%")
    max_robots: int = param(64, ge=1, le=64, doc="more robots than this is infeasible (not simulated)")
    weights: list[float] = param(factory=lambda: [0.6, 0.2, 0.2], length=3, ge=0, le=1e3,
                                 doc="alpha_1..3 of eq. 11 for distance, theta_max, theta_mean")
    angle_scale_deg: float = param(90.0, gt=0, le=180,
                                   doc="deg, theta at which a normalised angle objective reaches 0")
    fuel_budget_n_s: float = param(150.0, gt=0, le=1e6,
                                   doc="impulse integral |T| dt (N s) a team may spend; f1 is the "
                                       "distance it buys")
    time_limit_s: float = param(120.0, gt=0, le=7200, doc="s, sim time after which a fitness climb stops")
    physics_substeps: int = param(4, ge=1, le=100,
                                  doc="physics steps unrolled in the fitness climb's native step (fewer "
                                      "compile faster; a frame repeats it)")
    workers: int = param(2, ge=1, le=64, doc="processes sharing the fitness simulations")
    seed_offset: int = param(0, ge=0, le=2**32 - 1, doc="NSGA-II seed = mission.seed + seed_offset")


@dataclass(frozen=True)
class MavlinkSection:
    """Commanding over MAVLink 2 in the SIL (issue 5); see docs/mavlink.md."""
    key_file: str = param("", doc="32-byte signing key file (craterhaul gcs keygen), relative to the profile; "
                                  "empty: unsigned, with a warning")
    ground_system_id: int = param(255, ge=1, le=255, doc="MAVLink system id of the ground station")
    upload_plan: bool = param(False, doc="the ground plans ([planner]) before the start, uploads each robot's "
                                         "landings as a mission and sends RUN_PLAN")
    heartbeat_hz: float = param(1.0, gt=0, le=1000, doc="Hz, HEARTBEAT rate (sim time)")
    sys_status_hz: float = param(1.0, ge=0, le=1000, doc="Hz, SYS_STATUS rate; 0 off")
    local_position_hz: float = param(10.0, ge=0, le=1000, doc="Hz, LOCAL_POSITION_NED rate; 0 off")
    grip_state_hz: float = param(5.0, ge=0, le=1000, doc="Hz, GRIP_STATE rate; 0 off")
    tether_state_hz: float = param(5.0, ge=0, le=1000, doc="Hz, TETHER_STATE rate; 0 off")
    hop_progress_hz: float = param(2.0, ge=0, le=1000, doc="Hz, HOP_PROGRESS rate; 0 off")
    payload_estimate_hz: float = param(5.0, ge=0, le=1000, doc="Hz, PAYLOAD_ESTIMATE rate; 0 off")


@dataclass(frozen=True)
class SilSection:
    """The multi-process run's rules for a robot gone from the bus (docs/endings.md)."""
    robot_lost_after_s: float = param(6.0, gt=0, le=600, doc="s of wall time the lockstep holds for a robot gone "
                                      "from the bus (a hang or a crash), or on it without answering, before it "
                                      "counts as lost")
    loss_watch_s: float = param(5.0, ge=0, le=600, doc="s of sim time the survivors are watched holding after a "
                                "robot is lost before the mission ends in failure (0: at once)")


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
    faults: list[Fault] = param(factory=FaultList, doc="[[faults]]: faults applied at their sim time")
    terrain: TerrainSection = param(factory=TerrainSection)
    planner: PlannerSection = param(factory=PlannerSection)
    optimizer: OptimizerSection = param(factory=OptimizerSection)
    mavlink: MavlinkSection = param(factory=MavlinkSection)
    campaign: CampaignSection = param(factory=CampaignSection)
    sil: SilSection = param(factory=SilSection)
    source: str = param("<defaults>", doc="where the profile was read from")

    def key_file_path(self) -> Path:
        """Where `mavlink.key_file` is: a relative path is taken from the profile's own directory."""
        path = Path(self.mavlink.key_file).expanduser()
        if not path.is_absolute() and self.source not in ("", "<defaults>", "<dict>"):
            path = Path(self.source).resolve().parent / path
        return path


def _check_team(profile: Profile) -> None:
    """The team, the payload and the slope: sizes that must agree, places inside the region."""
    env, payload, robots = profile.environment, profile.payload, profile.robots
    if len(robots.attach_angles_deg) != robots.count:
        raise ProfileError(
            f"robots.attach_angles_deg = {shown(robots.attach_angles_deg)}: has {len(robots.attach_angles_deg)} "
            f"tether nodes but robots.count = {robots.count}")
    for key in ("extent_x_m", "extent_y_m"):
        low, high = getattr(env, key)
        if not low < high:
            raise ProfileError(f"environment.{key} = {[low, high]!r}: the first bound must be below the second")
    for key in ("start", "goal"):
        x, y, z = getattr(payload, key)
        (x0, x1), (y0, y1) = env.extent_x_m, env.extent_y_m
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise ProfileError(f"payload.{key} = {getattr(payload, key)!r}: outside the slope's extent "
                               f"x in [{x0:g}, {x1:g}], y in [{y0:g}, {y1:g}]")
        if abs(z) > 0.1:  # the plant puts the payload on the plane; a z off it is a typo, not a start
            raise ProfileError(f"payload.{key} = {getattr(payload, key)!r}: z must be within 0.1 m of the plane "
                               "(the payload rests on it)")
    _check_tether_stretch(profile)
    weight = robots.mass_kg * env.gravity_m_s2
    if not robots.thrust_max_n > weight:
        raise ProfileError(
            f"robots.thrust_max_n = {robots.thrust_max_n!r}: must exceed the robot's weight m_r g = "
            f"{weight:.4g} N (robots.mass_kg = {robots.mass_kg!r}, environment.gravity_m_s2 = "
            f"{env.gravity_m_s2!r}), or no robot can hop off the slope and up it")


def _check_tether_stretch(profile: Profile) -> None:
    """The team starts holding the payload at rest: its weight along the slope, shared by N tethers,
    stretches each by M g sin(theta) / (N k_t) at the least; past 5 l_0 that is no tether (the robots'
    starting slots, R_0 + node + (l_0 + stretch) u, run off to wherever the division puts them)."""
    env, payload, tether, count = profile.environment, profile.payload, profile.tether, profile.robots.count
    along = payload.mass_kg * env.gravity_m_s2 * math.sin(math.radians(env.slope_deg))
    stretch = along / (count * tether.stiffness_n_m)
    if stretch > 5 * tether.rest_length_m:
        raise ProfileError(
            f"tether.stiffness_n_m = {tether.stiffness_n_m!r}: {count} tethers (robots.count) hold payload.mass_kg "
            f"= {payload.mass_kg!r} on environment.slope_deg = {env.slope_deg!r} only stretched {stretch:.4g} m "
            f"each; must be at most 5 x tether.rest_length_m = {5 * tether.rest_length_m:g} m")


def _check_rates(profile: Profile) -> None:
    """The plant's step, the flight software's frame and the sensor epochs."""
    sim, sensors, hop = profile.simulation, profile.sensors, profile.hop
    ratio = sim.physics_rate_hz / sim.fsw_rate_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ProfileError(f"simulation.fsw_rate_hz = {sim.fsw_rate_hz!r}: must divide "
                           f"simulation.physics_rate_hz = {sim.physics_rate_hz!r} into whole steps")
    if round(ratio) > MAX_PHYSICS_STEPS_PER_FRAME:
        raise ProfileError(
            f"simulation.physics_rate_hz = {sim.physics_rate_hz!r}: {round(ratio)} physics steps per frame of "
            f"simulation.fsw_rate_hz = {sim.fsw_rate_hz!r}; must be at most {MAX_PHYSICS_STEPS_PER_FRAME} "
            "(the plant compiles each frame's steps to native code)")
    for key in ("beacon_rate_hz", "payload_fix_rate_hz"):
        if getattr(sensors, key) > sim.fsw_rate_hz:
            raise ProfileError(f"sensors.{key} = {getattr(sensors, key)!r}: must be at most "
                               f"simulation.fsw_rate_hz = {sim.fsw_rate_hz!r} (sensors are read once a frame)")
    interval = hop.duration_s / hop.intervals
    if interval * sim.fsw_rate_hz < 1 - 1e-9:
        raise ProfileError(
            f"hop.duration_s = {hop.duration_s!r}: its {hop.intervals} intervals (hop.intervals) of "
            f"{interval:.4g} s must each last at least one frame of simulation.fsw_rate_hz = {sim.fsw_rate_hz!r} "
            f"(hop.duration_s >= {hop.intervals / sim.fsw_rate_hz:.4g} s)")


def _oscillators(profile: Profile) -> list[tuple[str, str, float, list[tuple[str, float]]]]:
    """What the integrator must resolve: (spring or damper, mass key, mass, [(key, its share)]).

    The robot carries its spines' anchor, its tether and the ground under a landing; the payload its
    tethers and the ground; its rotation the torsion spring and the tethers on the rim.
    """
    p, robots, tether, grip, contact = profile.payload, profile.robots, profile.tether, profile.grip, profile.contact
    n, r2 = robots.count, p.radius_m ** 2
    landing = 1.5 * contact.stiffness_n_m15 * math.sqrt(LANDING_PENETRATION_M)
    robot, payload, spin = ("robots.mass_kg", robots.mass_kg), ("payload.mass_kg", p.mass_kg), \
        ("payload.inertia_kg_m2", p.inertia_kg_m2)
    return [
        ("spring", *robot, [("grip.anchor_stiffness_n_m", grip.anchor_stiffness_n_m),
                            ("tether.stiffness_n_m", tether.stiffness_n_m), ("contact.stiffness_n_m15", landing)]),
        ("spring", *payload, [("contact.stiffness_n_m15", landing),
                              ("tether.stiffness_n_m", n * tether.stiffness_n_m)]),
        ("spring", *spin, [("tether.stiffness_n_m", n * tether.stiffness_n_m * r2),
                           ("payload.torsion_stiffness_n_m_rad", p.torsion_stiffness_n_m_rad)]),
        ("damper", *robot, [("grip.anchor_damping_n_s_m", grip.anchor_damping_n_s_m),
                            ("tether.damping_n_s_m", tether.damping_n_s_m),
                            ("contact.damping_n_s_m", contact.damping_n_s_m)]),
        ("damper", *payload, [("payload.friction_n_s_m", p.friction_n_s_m),
                              ("tether.damping_n_s_m", n * tether.damping_n_s_m),
                              ("contact.damping_n_s_m", contact.damping_n_s_m)]),
        ("damper", *spin, [("payload.torsion_damping_n_m_s_rad", p.torsion_damping_n_m_s_rad),
                           ("tether.damping_n_s_m", n * tether.damping_n_s_m * r2)]),
    ]


def _check_stability(profile: Profile) -> None:
    """Every spring and damper slow enough for the fixed step 1 / physics_rate_hz (explicit integration).

    The message names the largest share (the key to change) and the mass it acts on.
    """
    rate = profile.simulation.physics_rate_hz
    for kind, mass_key, mass, shares in _oscillators(profile):
        total = sum(share for _, share in shares)
        key = max(shares, key=lambda item: item[1])[0]
        named = f"{key} = {_key_value(profile, key)!r} with {mass_key} = {mass!r}"
        if kind == "spring" and math.sqrt(total / mass) / rate > MAX_OMEGA_DT:
            omega = math.sqrt(total / mass)
            raise ProfileError(
                f"{named}: the stiffest oscillation, {omega:.4g} rad/s, needs simulation.physics_rate_hz >= "
                f"{omega / MAX_OMEGA_DT:.4g} (now {rate:g}; omega dt must be <= {MAX_OMEGA_DT}): "
                "soften it, add mass, or step faster")
        if kind == "damper" and total / mass / rate > MAX_DAMPING_DT:
            raise ProfileError(
                f"{named}: the damping rate c/m = {total / mass:.4g} 1/s needs simulation.physics_rate_hz >= "
                f"{total / mass / MAX_DAMPING_DT:.4g} (now {rate:g}; c dt / m must be <= {MAX_DAMPING_DT})")


def _key_value(profile: Profile, key: str) -> Any:
    section, name = key.split(".")
    return getattr(getattr(profile, section), name)


def _check_beacons(profile: Profile) -> None:
    """Enough beacons, spread over the plane, around the payload's way: else the fix is singular."""
    beacons = profile.sensors.beacons
    for i, beacon in enumerate(beacons):
        if len(beacon) != 3:
            raise ProfileError(f"sensors.beacons[{i}] = {shown(beacon)}: must be [x, y, z]")
    if not 3 <= len(beacons) <= 16:
        raise ProfileError(f"sensors.beacons = {shown(beacons)}: {len(beacons)} beacons; must be 3 to 16 "
                           "(3 for a fix; each adds a sensor column to the native step)")
    for i, a in enumerate(beacons):
        for j in range(i):
            if math.dist(a, beacons[j]) < 0.5:
                raise ProfileError(f"sensors.beacons[{i}] = {a!r}: {math.dist(a, beacons[j]):.3g} m from "
                                   f"sensors.beacons[{j}] = {beacons[j]!r}; beacons must be at least 0.5 m apart")
    xs, ys = [b[0] for b in beacons], [b[1] for b in beacons]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs) / len(xs)
    syy = sum((y - my) ** 2 for y in ys) / len(ys)
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / len(xs)
    # The narrowest spread of the beacons over the plane: 0 when they stand on one line.
    narrowest = math.sqrt(max(0.0, (sxx + syy) / 2 - math.hypot((sxx - syy) / 2, sxy)))
    if narrowest < 1.0:
        raise ProfileError(f"sensors.beacons = {shown(beacons)}: nearly on one line (spread {narrowest:.3g} m "
                           "across it); they must span the plane, at least 1 m (RMS) in every direction")
    for key in ("start", "goal"):
        x, y, _ = getattr(profile.payload, key)
        if not (min(xs) <= x <= max(xs) and min(ys) <= y <= max(ys)):
            raise ProfileError(f"payload.{key} = {getattr(profile.payload, key)!r}: outside the beacons' area "
                               f"x in [{min(xs):g}, {max(xs):g}], y in [{min(ys):g}, {max(ys):g}] (sensors.beacons)")


def _check_planning(profile: Profile) -> None:
    """The planner's inputs: robot positions one per robot, a terrain grid that fits in memory."""
    planner, terrain, count = profile.planner, profile.terrain, profile.robots.count
    for key in ("start_m", "goal_m"):
        points = getattr(planner, key)
        if points and (len(points) != count or any(len(point) != 2 for point in points)):
            raise ProfileError(f"planner.{key} = {shown(points)}: must be empty or one [x, y] per robot "
                               f"(robots.count = {count})")
    env = profile.environment
    # The planner's grid: the patch of a synthetic crater, the [environment] extent of the plane.
    area_key, size = (("terrain.patch_size_m", terrain.patch_size_m) if terrain.model == "synthetic_crater" else
                      ("environment.extent_*_m", [env.extent_x_m[1] - env.extent_x_m[0],
                                                  env.extent_y_m[1] - env.extent_y_m[0]]))
    cells = max(size) / terrain.cell_size_m
    if terrain.model != "file" and cells > MAX_TERRAIN_CELLS_PER_SIDE:
        raise ProfileError(f"terrain.cell_size_m = {terrain.cell_size_m!r}: {cells:.0f} cells across "
                           f"{area_key} = {size!r}; must be at most {MAX_TERRAIN_CELLS_PER_SIDE}")
    if terrain.model == "synthetic_crater":  # the patch's own frame: x in [0, size_x], y in [0, size_y]
        for key in ("start", "goal"):
            x, y, _ = getattr(profile.payload, key)
            if not (0 <= x <= size[0] and 0 <= y <= size[1]):
                raise ProfileError(f"payload.{key} = {getattr(profile.payload, key)!r}: outside the terrain patch "
                                   f"x in [0, {size[0]:g}], y in [0, {size[1]:g}] (terrain.patch_size_m)")
    boulders = terrain.boulder_density_per_m2 * terrain.patch_size_m[0] * terrain.patch_size_m[1]
    if terrain.model == "synthetic_crater" and boulders > MAX_BOULDERS:
        raise ProfileError(f"terrain.boulder_density_per_m2 = {terrain.boulder_density_per_m2!r}: {boulders:.3g} "
                           f"boulders on terrain.patch_size_m = {terrain.patch_size_m!r}; must be at most "
                           f"{MAX_BOULDERS}")


def _check_campaign(profile: Profile) -> None:
    """The campaign's ranges: low <= high, kinds given, targets in the team."""
    campaign = profile.campaign
    for key in ("seeds", "start_s", "duration_s", "magnitude", "sensor_noise_scale"):
        low, high = getattr(campaign, key)
        if low > high:
            raise ProfileError(f"campaign.{key} = {shown(getattr(campaign, key))}: must be [low, high] with "
                               "low <= high")
    if not campaign.fault_kinds:
        raise ProfileError("campaign.fault_kinds = []: must name at least one kind ('none': runs without faults)")
    for i, target in enumerate(campaign.targets):
        if target >= profile.robots.count:
            raise ProfileError(f"campaign.targets[{i}] = {target}: must be below robots.count = "
                               f"{profile.robots.count}")


def _check_faults(profile: Profile) -> None:
    """Each [[faults]] entry: robots in the team, a link between two of them, a magnitude its kind can mean."""
    count = profile.robots.count
    for i, fault in enumerate(profile.faults):
        info = KINDS[FaultKind(fault.kind)]
        if fault.target >= count:
            raise ProfileError(f"faults[{i}].target = {fault.target}: must be below robots.count = {count}")
        if fault.kind in LINK_KINDS and (fault.peer >= count or fault.peer == fault.target):
            raise ProfileError(f"faults[{i}].peer = {fault.peer}: a link's other end must be another robot below "
                               f"robots.count = {count}, or -1 (every other robot)")
        if fault.magnitude > info.magnitude_max:
            raise ProfileError(f"faults[{i}].magnitude = {fault.magnitude!r}: must be <= {info.magnitude_max:g} "
                               f"for {fault.kind} ({info.unit})")
        if fault.kind == FaultKind.ROBOT_HUNG and fault.duration_s == 0:
            raise ProfileError(f"faults[{i}].duration_s = 0.0: a robot_hung fault must last > 0 s (robot_killed: "
                               "for good)")


def _check_whole(profile: Profile) -> None:
    """Checks that span sections."""
    _check_team(profile)
    _check_beacons(profile)
    _check_rates(profile)
    _check_stability(profile)
    _check_planning(profile)
    _check_campaign(profile)
    _check_faults(profile)


def profile_from_dict(raw: dict[str, Any], source: str = "<dict>") -> Profile:
    """Validate a parsed TOML table into a `Profile`."""
    raw = {k: v for k, v in raw.items() if k != "source"}
    profile = build_section(Profile, raw, "")
    profile = dataclasses.replace(profile, source=source)
    _check_whole(profile)
    return profile


def _read_text(path: Path) -> str:
    """The file as text: at most MAX_PROFILE_BYTES of UTF-8 (a device or a huge file is never read whole)."""
    try:
        with open(path, "rb") as file:
            data = file.read(MAX_PROFILE_BYTES + 1)
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such profile file") from None
    except OSError as error:
        raise ProfileError(f"{path}: cannot read ({error.strerror})") from None
    if len(data) > MAX_PROFILE_BYTES:
        raise ProfileError(f"{path}: more than {MAX_PROFILE_BYTES // 1024} KiB; a profile is a few kB of TOML "
                           f"(the shipped ones are under 4 KiB)")
    data = data.removeprefix(codecs.BOM_UTF8)  # an editor's byte order mark is no TOML, and no mistake of the user's
    try:
        return data.decode("utf-8")  # (after the mark: the line and column below count the user's bytes)
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        column = error.start - (data.rfind(b"\n", 0, error.start) + 1) + 1
        raise ProfileError(f"{path}: byte 0x{data[error.start]:02x} at line {line}, column {column} is not UTF-8; "
                           "a profile must be UTF-8 text") from None


def _check_complete(raw: dict[str, Any], path: Path) -> None:
    """A mission profile gives every key of the sections that shape the run (MISSION_SECTIONS).

    A file cut short would otherwise run with whatever it lost at its defaults. Only a file of
    [surface] alone (what `craterhaul grip` analyses) may leave them out.
    """
    if set(raw) <= {"surface"}:
        return
    missing = []
    for name in MISSION_SECTIONS:
        if name not in raw:
            missing.append(f"[{name}]")
            continue
        _, section_fields = _section_fields(_section_fields(Profile)[0][name])
        missing += [f"{name}.{key}" for key in section_fields if key not in raw[name]]
    if missing:
        listed = ", ".join(missing[:6]) + (f" and {len(missing) - 6} more" if len(missing) > 6 else "")
        raise ProfileError(f"{path}: incomplete (cut short?): missing {listed}; a mission profile gives every key "
                           f"of [{'], ['.join(MISSION_SECTIONS)}] (see mission_profiles/)")


def load_profile(path: str | Path) -> Profile:
    """Read and validate a mission profile; every problem is a `ProfileError` with one line."""
    path = Path(path)
    text = _read_text(path)
    try:
        raw = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, ValueError) as error:  # ValueError: an integer of over 4300 digits
        raise ProfileError(f"{path}: not valid TOML ({' '.join(str(error).split())})") from None
    except RecursionError:
        raise ProfileError(f"{path}: not valid TOML (arrays or tables nested too deeply)") from None
    if not raw:  # a blank file named by mistake would otherwise run a whole mission on the defaults
        raise ProfileError(f"{path}: an empty profile (no tables); mission_profiles/ holds whole scenarios")
    profile = profile_from_dict(raw, source=str(path))
    _check_complete(raw, path)  # after the values: a bad one is named even in a partial file
    _check_faults_in_time(profile)
    return profile


def _check_faults_in_time(profile: Profile) -> None:
    """A file's [[faults]] entry starting at or after mission.time_limit_s never acts: a typo (seconds for
    frames, a limit cut), refused. A campaign's runs are checked against their own limit before the first
    (`craterhaul.app.campaign.check_campaign`), so a `--sil` run's file always passes."""
    limit = profile.mission.time_limit_s
    for i, fault in enumerate(profile.faults):
        if fault.start_s >= limit and KINDS[FaultKind(fault.kind)].timed:  # an untimed one acts from the start
            raise ProfileError(f"faults[{i}].start_s = {fault.start_s!r}: at or after mission.time_limit_s = "
                               f"{limit!r}; the run ends before the fault acts")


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
    arrays = {k: v for k, v in data.items() if isinstance(v, list) and v and all(isinstance(x, dict) for x in v)}
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict) and k not in arrays
               and not (k == "faults" and v == [])}
    for k, v in scalars.items():
        lines.append(f"{k} = {value(v)}")
    for name, table in data.items():
        if isinstance(table, dict):
            lines.append(f"\n[{name}]")
            lines.extend(f"{k} = {value(v)}" for k, v in table.items() if v is not None)
    for name, tables in arrays.items():  # arrays of tables last: a [[faults]] entry ends at the next header
        for table in tables:
            lines.append(f"\n[[{name}]]")
            lines.extend(f"{k} = {value(v)}" for k, v in table.items() if v is not None)
    return "\n".join(lines).lstrip("\n") + "\n"
