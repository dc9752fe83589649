"""The review's terrain invariant: every robot and payload sample of the plant's truth against the mission's terrain.

A sample breaks it when
  - the body is ON an obstacle cell (`Terrain.is_obstacle`: too steep, a step over one hop, no data, or off the
    map), on meaning within `ON_SURFACE_M` of the surface along the local normal (a robot in flight over a
    boulder is not on it; the payload never leaves the ground), or
  - the body is deeper below the surface than its contact allows (`contact_bound_m`): the penetration along the
    local normal is more than the Hertz contact k_c delta^1.5 gives at `LOAD_FACTOR` = 3 times the body's
    weight, `(3 m g / k_c)^(2/3)`, or, for a robot, more than a landing at `LANDING_SPEED_M_S` = 1 m/s along
    the normal presses in (its kinetic energy into the contact, 1/2 m v^2 = 2/5 k_c delta^2.5:
    `(5 m v^2 / (4 k_c))^(2/5)`), whichever is deeper. With k_c = 1e5 N/m^1.5: a 1 kg robot 10.9 mm (the
    landing), the 10 kg payload 6.2 mm on the Moon, 10.7 mm on Mars (its weight).

The penetration is measured as the plant measures it: along the normal of the tangent plane taken where the
body is (`Terrain.tangent_planes`, `craterhaul.model.surface_gap`), so a body resting where the plant put it
reads its static penetration `(m g_n / k_c)^(2/3)`, a third of the bound's load. A landing presses deeper
for a moment: on climb_up_15deg the deepest robot sample is 3.4 mm (5.5 times its 0.63 mm at rest, a landing
at about 0.23 m/s), within the 10.9 mm of a 1 m/s landing (docs/review.md, "Terrain"), while a plant that
ignores the relief (the old plane plant on a crater: 0.23 m deep) or a body 5 cm inside the ground breaks it.

The terrain is the profile's (`terrain_from_profile`), the profile being the one the log carries on its
`ground/profile` channel or one the caller names.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from craterhaul.profile import Profile
from craterhaul.terrain import Terrain, terrain_from_profile

LOAD_FACTOR = 3.0  # the contact's bound: its penetration at this many times the body's weight
LANDING_SPEED_M_S = 1.0  # a robot's hardest landing allowed for: five times the gait's 0.2 m/s hop speed
ON_SURFACE_M = 0.02  # a body this close to the surface (along the normal) stands on its cell


def contact_bound_m(mass_kg: float, gravity_m_s2: float, stiffness_n_m15: float,
                    landing_speed_m_s: float = 0.0, load_factor: float = LOAD_FACTOR) -> float:
    """The deepest penetration the Hertz contact k_c delta^1.5 allows: delta at `load_factor` times the weight,
    or where a landing at `landing_speed_m_s` along the normal stops (1/2 m v^2 = 2/5 k_c delta^2.5)."""
    loaded = (load_factor * mass_kg * gravity_m_s2 / stiffness_n_m15) ** (2.0 / 3.0)
    landed = (1.25 * mass_kg * landing_speed_m_s ** 2 / stiffness_n_m15) ** 0.4
    return max(loaded, landed)


@dataclass
class TerrainBreak:
    """The first sample that breaks the invariant, and how many do."""

    time_s: float
    body: str
    x_m: float
    y_m: float
    why: str
    samples: int  # body samples that break it, over the whole log

    def detail(self) -> str:
        return f"{self.body} at ({self.x_m:.2f}, {self.y_m:.2f}) m, t = {self.time_s:.3f} s: {self.why}"


@dataclass
class TerrainJudgement:
    """What the terrain check found: the first break (None: held) and the figures behind it."""

    first_break: TerrainBreak | None
    robot_bound_m: float
    payload_bound_m: float
    deepest_robot_m: float  # the deepest penetration of any robot sample (negative: never touched)
    deepest_payload_m: float
    obstacle_samples: int
    too_deep_samples: int
    source: str

    def as_dict(self) -> dict:
        return {"terrain": self.source, "robot_bound_m": self.robot_bound_m,
                "payload_bound_m": self.payload_bound_m, "deepest_robot_m": self.deepest_robot_m,
                "deepest_payload_m": self.deepest_payload_m, "obstacle_samples": self.obstacle_samples,
                "too_deep_samples": self.too_deep_samples}


class TerrainCheck:
    """The profile's terrain and its bodies' contact bounds; `judge` reads a whole truth series at once."""

    def __init__(self, profile: Profile, terrain: Terrain | None = None):
        self.terrain = terrain_from_profile(profile) if terrain is None else terrain
        g, k = profile.environment.gravity_m_s2, profile.contact.stiffness_n_m15
        self.robot_bound_m = contact_bound_m(profile.robots.mass_kg, g, k, LANDING_SPEED_M_S)
        self.payload_bound_m = contact_bound_m(profile.payload.mass_kg, g, k)
        self.source = f"{profile.terrain.model} ({self.terrain.source})"

    def penetration_m(self, points: np.ndarray) -> np.ndarray:
        """(n,) depth below the surface along the local normal of points (n, 3) (negative: above it)."""
        planes = self.terrain.tangent_planes(points[:, 0], points[:, 1])
        norm = np.sqrt(1.0 + planes[:, 1] ** 2 + planes[:, 2] ** 2)
        return (planes[:, 0] - points[:, 2]) / norm

    def judge(self, times: np.ndarray, robots: np.ndarray, payload: np.ndarray) -> TerrainJudgement:
        """times (n,), robot positions (n, R, 3), payload positions (n, 3) of the plant's truth."""
        times = np.asarray(times, dtype=float)
        robots = np.asarray(robots, dtype=float).reshape(len(times), -1, 3)
        payload = np.asarray(payload, dtype=float).reshape(len(times), 3)
        count = robots.shape[1]
        # Bodies side by side per sample: robots 0..R-1, then the payload (column R).
        points = np.concatenate([robots, payload[:, None, :]], axis=1)
        flat = points.reshape(-1, 3)
        depth = self.penetration_m(flat).reshape(len(times), count + 1)
        bounds = np.array([self.robot_bound_m] * count + [self.payload_bound_m])
        on_surface = depth >= -ON_SURFACE_M
        obstacle = self.terrain.is_obstacle(flat[:, 0], flat[:, 1]).reshape(depth.shape) & on_surface
        finite = np.isfinite(flat).all(axis=1).reshape(depth.shape)
        obstacle &= finite
        too_deep = (depth > bounds) & finite
        broken = obstacle | too_deep
        first = None
        if broken.any():
            k = int(np.argmax(broken.any(axis=1)))
            body = int(np.argmax(broken[k]))
            x, y = flat[k * (count + 1) + body, :2]
            why = (self._obstacle_reason(x, y) if obstacle[k, body]
                   else f"{depth[k, body] * 1e3:.1f} mm below the surface along its normal, more than the "
                        f"{bounds[body] * 1e3:.1f} mm its contact allows ({self._bound_words(body == count)})")
            first = TerrainBreak(float(times[k]), "payload" if body == count else f"robot {body}", float(x),
                                 float(y), why, int(broken.sum()))
        robot_depth, payload_depth = depth[:, :count], depth[:, count]
        return TerrainJudgement(
            first, self.robot_bound_m, self.payload_bound_m,
            float(np.nanmax(robot_depth)) if robot_depth.size else float("nan"),
            float(np.nanmax(payload_depth)) if payload_depth.size else float("nan"),
            int(obstacle.sum()), int(too_deep.sum()), self.source)

    @staticmethod
    def _bound_words(payload: bool) -> str:
        return f"{LOAD_FACTOR:g}x its weight" if payload else \
            f"{LOAD_FACTOR:g}x its weight or a {LANDING_SPEED_M_S:g} m/s landing"

    def _obstacle_reason(self, x: float, y: float) -> str:
        """Why the cell at (x, y) is an obstacle, in words with the limits it passes."""
        terrain = self.terrain
        if not bool(terrain.contains(x, y)):
            x_min, x_max, y_min, y_max = terrain.extent
            return f"off the terrain (x {x_min:g}..{x_max:g} m, y {y_min:g}..{y_max:g} m)"
        j, i = terrain.nearest_index(x, y)
        if np.isnan(terrain.heights[j, i]):
            return "on an obstacle cell: no height data"
        slope, step = float(terrain.slope_map[j, i]), float(terrain.step_map[j, i])
        reasons = []
        if slope > terrain.slope_limit_deg:
            reasons.append(f"slope {slope:.1f}° > {terrain.slope_limit_deg:g}°")
        if step > terrain.max_step_m:
            reasons.append(f"step {step:.2f} m > {terrain.max_step_m:g} m within {terrain.step_span_m:g} m")
        return "on an obstacle cell (" + ", ".join(reasons) + ")"


PROFILE_TOPIC = "ground/profile"  # the channel on which the ground records the mission's profile


def profile_record(profile: Profile) -> dict:
    """What the ground records on `PROFILE_TOPIC` at the start of a run: the profile's tables and where it was read
    from (a terrain file's relative path is resolved beside it)."""
    from craterhaul.profile import profile_to_dict

    return {"source": str(profile.source), "profile": profile_to_dict(profile)}


def profile_from_record(record: dict) -> Profile:
    """The profile a `profile_record` holds (checked as a loaded profile is)."""
    from craterhaul.profile import profile_from_dict

    return profile_from_dict(record["profile"], source=str(record.get("source", "<dict>")))
