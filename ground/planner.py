"""Path planning for the tethered team over terrain with OMPL (paper section VIII).

The state is every robot's (x, y) in the slope frame: a 2N-D real vector space (the paper's 6-D for
three robots). The payload is not in the state: once a team path is found, the payload's static equilibrium
under the team is followed along it (craterhaul.statics, by continuation) and checked (the paper's lazy
check): its disk clear of obstacles and the map's edge, no jump as long as a hop, every landing held by the
robot's thrust; where a check fails, that region is blocked for the team centroid and the team re-planned.
Separation bounds (the paper's ||p0 - p1|| < p/2, ||p1 - p2|| < p/2, generalised to consecutive
robots within max_separation_m and every pair at least min_spacing_m apart) are inequalities, so
they live in the validity checker: OMPL's constrained spaces model equalities only (see
docs/planning.md). KPIECE-family planners get the team centroid as their projection. A solved path is
cut into hops no longer than max_hop_m, one robot moving at a time. The endpoint formations rest the payload
where asked, turned to face the local pull, so the formation turns along the route as the fall line does.
Every search and simplification is bounded by a count of steps (`SearchBudget`), not by the clock, so a profile
and seed give the same plan on a quiet machine and a busy one; time_limit_s is only a wall-clock guard.
"""

from __future__ import annotations

import itertools
import math
import time
import weakref
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from craterhaul.checks import check_number
from craterhaul.errors import UserError
from craterhaul.model import PhysicalConstants
from craterhaul.statics import (
    SurfacePull,
    equilibrium_formation,
    node_positions_body,
    payload_equilibrium,
    tether_pulls,
    translate_team,
)
from craterhaul.terrain import Terrain

if TYPE_CHECKING:
    from craterhaul.profile import Profile

# Chosen by bench/bench_planner.py (docs/benchmarks.md): fastest median with every query solved.
DEFAULT_ALGORITHM = "BKPIECE1"
PAPER_ALGORITHM = "LBKPIECE1"
# Steps of search for the whole plan (docs/planning.md, "Search budget"): the shipped profiles' plans and the
# bench's queries need at most about 0.3 million; a hopeless search spends this in about the 5 s of CPU that the
# old wall-clock limit gave it (0.4-0.65 million steps per CPU second, bench_planner.py and the test slope).
DEFAULT_SEARCH_BUDGET = 2_500_000
# A validity check counts this many steps of the budget: it costs about 4 times the CPU of an evaluation of the
# termination condition (5 us against 1.3 us, hopeless searches on the test slope), so that a budget buys about the
# same CPU time from planners that check every motion (BKPIECE1, RRTConnect) and from lazy ones (LBKPIECE1).
CHECK_STEPS = 4
# A re-plan around blocked regions gets this share of the budget; a simplification this share of its search's.
REPLAN_SHARE = 0.2
SIMPLIFY_SHARE = 0.25


class PlanningFailed(UserError):
    """No acceptable plan within the limits; the message says why in one line."""


class PlannerInputError(UserError, ValueError):
    """A planner argument out of range: a ValueError for API callers, a UserError (exit 2) on the CLI."""


def _check(name: str, value, low: float = 0.0, strict: bool = True, integer: bool = False) -> None:
    check_number(name, value, low, strict, integer, error=PlannerInputError)


def _points(name: str, value, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """`value` as a finite float array (of `shape`, -1 for any length), or a PlannerInputError naming it."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise PlannerInputError(f"{name} = {value!r}: must be numbers") from None
    if shape is not None and (array.ndim != len(shape) or any(
            want not in (-1, got) for want, got in zip(shape, array.shape, strict=True))):
        wanted = " x ".join("N" if want == -1 else str(want) for want in shape)
        raise PlannerInputError(f"{name} = {array.tolist()}: must be {wanted}, not shape {array.shape}")
    if not np.isfinite(array).all():
        raise PlannerInputError(f"{name} = {array.tolist()}: must be finite")
    return array


@dataclass(frozen=True)
class PlannerSettings:
    """How to plan; mirrors the profile's [planner] section (robot_radius_m from [robots])."""

    algorithm: str = DEFAULT_ALGORITHM
    # The wall-clock guard only (search_budget decides what is found): generous, so that a busy machine does not
    # end a search the budget would finish (a profile gives its own, planner.time_limit_s).
    time_limit_s: float = 60.0
    search_budget: int = DEFAULT_SEARCH_BUDGET
    range_m: float = 1.0
    projection_cell_m: float = 0.5
    max_separation_m: float = 2.5
    min_spacing_m: float = 0.4
    max_hop_m: float = 0.5
    payload_retries: int = 3
    simplify: bool = True
    robot_radius_m: float = 0.15
    seed: int = 1
    payload_proxy: bool = True
    payload_swing_m: float = 0.2
    # A landing is accepted when the robot's thrust can hold it against its tether and gravity along the
    # surface with this share of robots.thrust_max_n (the rest is the margin that arrests the hop).
    landing_hold_fraction: float = 0.9

    def __post_init__(self) -> None:
        # Up front: out of range, these give OMPL errors, misleading failures or silently bad plans.
        for name in ("time_limit_s", "range_m", "projection_cell_m", "max_separation_m", "max_hop_m",
                     "robot_radius_m"):
            _check(name, getattr(self, name))
        for name in ("min_spacing_m", "payload_swing_m"):
            _check(name, getattr(self, name), strict=False)
        _check("landing_hold_fraction", self.landing_hold_fraction)
        _check("payload_retries", self.payload_retries, integer=True)
        _check("search_budget", self.search_budget, low=1, integer=True)
        _check("seed", self.seed, integer=True)


@dataclass(frozen=True)
class PayloadModel:
    """The payload and its tethers as the planner sees them: a disk resting in static equilibrium under the
    robots' tethers (eq. 2 springs to its rim nodes at attach_angles_deg), gravity along the surface and its
    torsion spring (`craterhaul.statics.payload_equilibrium`); viscous friction (eq. 4) vanishes at rest.

    offset_m is the centroid-to-payload distance of the formation, used only by the proxy map; team_speed_m_s
    is kept for callers of the towed model it replaced. robot_mass_kg and thrust_max_n decide which landings a
    robot can hold.
    """

    radius_m: float = 1.0
    offset_m: float = 1.8
    mass_kg: float = 10.0
    gravity_m_s2: float = 3.71
    friction_n_s_m: float = 20.0
    team_speed_m_s: float = 0.07
    tether_stiffness_n_m: float = 20.0
    rest_length_m: float = 1.0
    attach_angles_deg: tuple[float, ...] = (60.0, 90.0, 120.0)
    torsion_stiffness_n_m_rad: float = 2.0
    robot_mass_kg: float = 1.0
    thrust_max_n: float = 12.0

    def __post_init__(self) -> None:
        for name in ("radius_m", "mass_kg", "tether_stiffness_n_m", "robot_mass_kg", "thrust_max_n"):
            _check(name, getattr(self, name))
        for name in ("offset_m", "gravity_m_s2", "friction_n_s_m", "team_speed_m_s", "rest_length_m",
                     "torsion_stiffness_n_m_rad"):
            _check(name, getattr(self, name), strict=False)
        _points("attach_angles_deg", self.attach_angles_deg, (-1,))

    def constants(self) -> PhysicalConstants:
        """The kernel's constants for the statics (the dynamic ones, unused at rest, set to harmless values)."""
        return PhysicalConstants(
            robot_mass=self.robot_mass_kg, payload_mass=self.mass_kg, payload_inertia=1.0,
            tether_stiffness=self.tether_stiffness_n_m, tether_damping=0.0, tether_rest_length=self.rest_length_m,
            contact_stiffness=1.0, contact_damping=0.0, payload_friction=self.friction_n_s_m,
            torsion_stiffness=self.torsion_stiffness_n_m_rad, torsion_damping=0.0, gravity=self.gravity_m_s2,
            slope=0.0, grip_sigmoid_k=1.0, anchor_stiffness=1.0, anchor_damping=0.0)


@dataclass
class TeamPlan:
    """A plan: dense team path (every state checked), landings, hop order and the payload path."""

    team_path: np.ndarray  # (K, N, 2): robot positions along the path
    landings: list[np.ndarray]  # per robot (L_i, 2); landing 0 is the start
    hop_order: list[tuple[int, int]]  # (robot_id, landing_index), one robot moving at a time
    payload_path: np.ndarray  # (K, 2)
    planner: str
    planning_time_s: float
    attempts: int
    max_hop_m: float
    blocked_regions: list[tuple[float, float, float]] = field(default_factory=list)  # payload (x, y, r)
    timings: dict[str, float] = field(default_factory=dict)  # solve_s, simplify_s over all attempts
    # Steps of the search budget spent over all attempts: "solve" (planner iterations), "simplify".
    steps: dict[str, int] = field(default_factory=dict)
    # How far the modelled payload path's first and last points lie from the payload's given start and
    # goal (None where not given): a micrometre or so for the profile's endpoint formations (docs/planning.md,
    # "Payload at rest").
    payload_start_miss_m: float | None = None
    payload_goal_miss_m: float | None = None
    payload_heading_deg: np.ndarray | None = None  # (K,): the payload's (and formation's) orientation phi
    payload_max_jump_m: float = 0.0  # largest distance between consecutive payload points
    landing_hold_n: float = 0.0  # the largest thrust a landing needs to hold (tether plus gravity along the surface)
    thrust_limit_n: float = 0.0  # what the plan allowed: landing_hold_fraction x thrust_max_n

    @property
    def turn_deg(self) -> float:
        """The formation's turn from start to goal (deg)."""
        if self.payload_heading_deg is None:
            return 0.0
        return float(self.payload_heading_deg[-1] - self.payload_heading_deg[0])

    @property
    def robot_count(self) -> int:
        return self.team_path.shape[1]


# --------------------------------------------------------------------------------------------
# Formation, maps and validity (numpy; the same rules the OMPL checker applies per state)


def formation(center_m: tuple[float, float], reach_m: float, attach_angles_deg: list[float]) -> np.ndarray:
    """Robots at reach_m from the payload centre along their tethers' rim angles (paper Fig. 2)."""
    a = np.radians(np.asarray(attach_angles_deg, dtype=float))
    return np.stack([center_m[0] + reach_m * np.cos(a), center_m[1] + reach_m * np.sin(a)], axis=1)


def payload_offset(reach_m: float, attach_angles_deg: list[float]) -> float:
    """Distance from the robots' centroid to the payload centre in the formation."""
    return float(np.linalg.norm(formation((0.0, 0.0), reach_m, attach_angles_deg).mean(axis=0)))


class TeamSpace:
    """The free space of the team on one terrain: robots on the obstacle map inflated by their radius,
    separation bounds, and blocked centroid disks from payload re-plans."""

    def __init__(self, terrain: Terrain, robots: int, settings: PlannerSettings,
                 payload: PayloadModel | None = None, pull: SurfacePull | None = None) -> None:
        self.terrain = terrain
        self.robots = robots
        self.settings = settings
        cell = terrain.cell_size_m
        radius_cells = settings.robot_radius_m / cell
        if radius_cells >= 0.5:
            r = int(math.ceil(radius_cells))
            yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
            disk = (xx * xx + yy * yy) <= radius_cells * radius_cells
            self.robot_blocked = ndimage.binary_dilation(terrain.obstacle_map, structure=disk)
        else:
            self.robot_blocked = terrain.obstacle_map.copy()
        # The map's edge is an obstacle for a robot as for the payload: its disk stays on the map, so a landing a
        # few centimetres off its point (the flight's landing error) still lands on the terrain.
        xs, ys = terrain.node_coordinates()
        x0, x1, y0, y1 = terrain.extent
        edge = np.minimum(np.minimum(xs - x0, x1 - xs)[None, :], np.minimum(ys - y0, y1 - ys)[:, None])
        self.robot_blocked |= edge < settings.robot_radius_m
        # Payload clearance: metres from each node to the nearest obstacle node (uninflated) or the map's edge.
        # A disk there must stay on the map too: the edge counts as an obstacle.
        xs, ys = terrain.node_coordinates()
        x0, x1, y0, y1 = terrain.extent
        to_edge = np.minimum(np.minimum(xs - x0, x1 - xs)[None, :], np.minimum(ys - y0, y1 - ys)[:, None])
        self.clearance_m = np.minimum(ndimage.distance_transform_edt(~terrain.obstacle_map) * cell, to_edge)
        self.blocked_regions: list[tuple[float, float, float]] = []
        # Payload proxy: where would the payload hang if the team centroid stood at each node? Its
        # rest point lies offset_m straight down-slope. A centroid node is blocked when that point is
        # within the payload radius (plus a swing allowance, plus any extra clearance that re-plans
        # demanded near a collision) of an obstacle, or off the map. One lookup per state; the full
        # equilibrium check still runs on every solution.
        self.payload_blocked: np.ndarray | None = None
        self.payload_radius_m = payload.radius_m if payload is not None else 0.0
        self.tether_reach_m = math.inf
        self._undo: list[np.ndarray] = []
        self._endpoints_free: list[np.ndarray] = []
        if payload is not None:
            xs, ys = terrain.node_coordinates()
            gx, gy = np.meshgrid(xs, ys)
            if pull is None:
                down = terrain.downslope(gx, gy) * payload.gravity_m_s2
            else:
                down = np.stack([pull.pull_x, pull.pull_y], axis=-1)
            norm = np.hypot(down[..., 0], down[..., 1])
            unit = np.where(norm[..., None] > 1e-9, down / np.maximum(norm, 1e-12)[..., None], [0.0, -1.0])
            # The formation's offset plus the tethers' stretch under the pull (shared by their components
            # along it): where the resting payload sits below a centroid.
            angles = np.radians(payload.attach_angles_deg)
            share = max(float(np.cos(angles - angles.mean()).sum()), 1.0)
            offset = payload.offset_m + payload.mass_kg * norm / (payload.tether_stiffness_n_m * share)
            self._rest_x = gx + offset * unit[..., 0]
            self._rest_y = gy + offset * unit[..., 1]
            # A steer, not a proof (the landing check is exact): robots farther than this from where the
            # payload rests pull their tethers harder than their thrust can hold at a landing.
            hold = settings.landing_hold_fraction * payload.thrust_max_n - payload.robot_mass_kg * float(norm.max())
            self.tether_reach_m = (payload.radius_m + payload.rest_length_m
                                   + max(hold, 0.0) / payload.tether_stiffness_n_m + settings.payload_swing_m)
            j, i = terrain.nearest_index(self._rest_x, self._rest_y)
            self._rest_clearance = np.where(terrain.contains(self._rest_x, self._rest_y),
                                            self.clearance_m[j, i], -1.0)
            self._extra_clearance = np.zeros(terrain.shape)
            self._update_payload_map()

    def _update_payload_map(self) -> None:
        s = self.settings
        allowance = np.maximum(self._extra_clearance, s.payload_swing_m if s.payload_proxy else 0.0)
        blocked = self._rest_clearance < self.payload_radius_m + allowance
        if not s.payload_proxy:
            blocked &= self._extra_clearance > 0  # only where a lazy re-plan asked for it
        for free in self._endpoints_free:
            blocked &= ~free
        self.payload_blocked = blocked

    def admit_endpoints(self, configs: list[np.ndarray]) -> None:
        """Endpoints whose exact rest is clear (checked by the caller) stay admissible for the search: the proxy
        map is cleared within 0.5 m of their centroids and the tether reach widened to hold their robots."""
        xs, ys = self.terrain.node_coordinates()
        gx, gy = np.meshgrid(xs, ys)
        for config in configs:
            c = config.mean(axis=0)
            self._endpoints_free.append(np.hypot(gx - c[0], gy - c[1]) <= 0.5)
            j, i = self.terrain.nearest_index(c[0], c[1])
            rest = np.array([self._rest_x[j, i], self._rest_y[j, i]])
            self.tether_reach_m = max(self.tether_reach_m, float(np.linalg.norm(config - rest, axis=1).max()) + 0.05)
        self._update_payload_map()

    def block_payload_region(self, hit_m: np.ndarray, keep_free: list[np.ndarray]) -> None:
        """Plan again with the region around a payload collision blocked: centroid nodes whose payload
        would rest within two payload radii of the hit need its clearance plus an allowance that
        grows by 0.15 m with every hit there, so the team swings wider. Nodes near the start's and
        goal's centroids stay free."""
        radius = 2.0 * self.payload_radius_m
        mask = np.hypot(self._rest_x - hit_m[0], self._rest_y - hit_m[1]) < radius
        xs, ys = self.terrain.node_coordinates()
        gx, gy = np.meshgrid(xs, ys)
        for c in keep_free:
            mask &= np.hypot(gx - c[0], gy - c[1]) > 0.5
        before = self._extra_clearance.copy()
        floor = self.settings.payload_swing_m if self.settings.payload_proxy else 0.0
        self._extra_clearance[mask] = np.maximum(self._extra_clearance[mask], floor) + 0.15
        self._undo.append(before)
        self.blocked_regions.append((float(hit_m[0]), float(hit_m[1]), radius))
        self._update_payload_map()

    def unblock_last(self) -> None:
        """Undo the last blocked region (it cut the way off)."""
        self._extra_clearance = self._undo.pop()
        self.blocked_regions.pop()
        self._update_payload_map()

    def robots_free(self, positions: np.ndarray) -> np.ndarray:
        """(..., N, 2) -> (...,): every robot inside the map on a free cell."""
        x, y = positions[..., 0], positions[..., 1]
        j, i = self.terrain.nearest_index(x, y)
        free = ~self.robot_blocked[j, i] & self.terrain.contains(x, y)
        return free.all(axis=-1)

    def separation_ok(self, positions: np.ndarray, slack_m: float = 0.0) -> np.ndarray:
        """Consecutive robots within max_separation_m (+ slack), every pair at least min_spacing_m."""
        s = self.settings
        consecutive = np.linalg.norm(np.diff(positions, axis=-2), axis=-1)
        ok = (consecutive <= s.max_separation_m + slack_m).all(axis=-1)
        if s.min_spacing_m > 0 and self.robots > 1:
            a, b = np.triu_indices(self.robots, 1)
            pair = np.linalg.norm(positions[..., a, :] - positions[..., b, :], axis=-1)
            ok &= (pair >= s.min_spacing_m - slack_m).all(axis=-1)
        return ok

    def centroid_free(self, positions: np.ndarray) -> np.ndarray:
        c = positions.mean(axis=-2)
        ok = np.ones(c.shape[:-1], dtype=bool)
        if self.payload_blocked is not None:
            j, i = self.terrain.nearest_index(c[..., 0], c[..., 1])
            ok &= ~self.payload_blocked[j, i]
        return ok

    def valid(self, positions: np.ndarray) -> np.ndarray:
        """The planner's validity rule, vectorised: (..., N, 2) -> (...,)."""
        return self.robots_free(positions) & self.separation_ok(positions) & self.centroid_free(positions)

    def explain_invalid(self, positions: np.ndarray, what: str) -> str:
        """A one-line reason why a team configuration is not allowed."""
        t, s = self.terrain, self.settings
        for r, (x, y) in enumerate(positions):
            if not bool(t.contains(x, y)):
                x0, x1, y0, y1 = t.extent
                return (f"{what}: robot {r} at ({x:.2f}, {y:.2f}) is outside the map "
                        f"x in [{x0:g}, {x1:g}], y in [{y0:g}, {y1:g}]")
            j, i = t.nearest_index(x, y)
            if t.obstacle_map[j, i]:
                return (f"{what}: robot {r} at ({x:.2f}, {y:.2f}) is on an obstacle (slope "
                        f"{float(t.slope_map[j, i]):.0f} deg, limit {t.slope_limit_deg:g}; step "
                        f"{float(t.step_map[j, i]):.2f} m, limit {t.max_step_m:g})")
            if self.robot_blocked[j, i]:
                return (f"{what}: robot {r} at ({x:.2f}, {y:.2f}) is within {s.robot_radius_m:g} m "
                        "of an obstacle")
        for r in range(self.robots - 1):
            d = float(np.linalg.norm(positions[r + 1] - positions[r]))
            if d > s.max_separation_m:
                return (f"{what}: robots {r} and {r + 1} are {d:.2f} m apart, over max_separation_m "
                        f"{s.max_separation_m:g}")
        for a in range(self.robots):
            for b in range(a + 1, self.robots):
                d = float(np.linalg.norm(positions[a] - positions[b]))
                if d < s.min_spacing_m:
                    return (f"{what}: robots {a} and {b} are {d:.2f} m apart, under min_spacing_m "
                            f"{s.min_spacing_m:g}")
        return (f"{what}: the payload hanging below the team centroid would overlap an obstacle or leave "
                "the map")

    def make_checker(self, margin_m: float, counter: list[int] | None = None):
        """A fast per-state Python checker for OMPL (plain lists and bytes: ~microseconds a call); each call adds
        one to counter[0] (the search budget's count of checks)."""
        t, s, n = self.terrain, self.settings, self.robots
        ny, nx = t.shape
        blocked = np.ascontiguousarray(self.robot_blocked, dtype=np.uint8).tobytes()
        x0, y0 = t.origin_m
        inv = 1.0 / t.cell_size_m
        # Tightened by margin_m so any configuration within a validity-checking step of a path state,
        # such as the mixed ones of a hop round, still meets the profile's bounds.
        max2 = max(s.max_separation_m - margin_m, 0.0) ** 2
        min2 = (s.min_spacing_m + margin_m) ** 2 if s.min_spacing_m > 0 else -1.0
        indices = range(2 * n)
        proxy = (np.ascontiguousarray(self.payload_blocked, dtype=np.uint8).tobytes()
                 if self.payload_blocked is not None else None)
        reach2 = self.tether_reach_m ** 2 if proxy is not None and math.isfinite(self.tether_reach_m) else -1.0
        rest_x = self._rest_x.ravel().tolist() if reach2 > 0 else []
        rest_y = self._rest_y.ravel().tolist() if reach2 > 0 else []
        counter = counter if counter is not None else [0]

        def is_valid(state) -> bool:
            counter[0] += 1
            v = [state[k] for k in indices]
            for r in range(n):
                i = int((v[2 * r] - x0) * inv + 0.5)
                j = int((v[2 * r + 1] - y0) * inv + 0.5)
                if i < 0 or j < 0 or i >= nx or j >= ny or blocked[j * nx + i]:
                    return False
            for r in range(n - 1):
                dx, dy = v[2 * r + 2] - v[2 * r], v[2 * r + 3] - v[2 * r + 1]
                if dx * dx + dy * dy > max2:
                    return False
            if min2 > 0:
                for a in range(n):
                    for b in range(a + 1, n):
                        dx, dy = v[2 * b] - v[2 * a], v[2 * b + 1] - v[2 * a + 1]
                        if dx * dx + dy * dy < min2:
                            return False
            if proxy is not None:
                cx, cy = sum(v[0::2]) / n, sum(v[1::2]) / n
                i = min(max(int((cx - x0) * inv + 0.5), 0), nx - 1)
                j = min(max(int((cy - y0) * inv + 0.5), 0), ny - 1)
                if proxy[j * nx + i]:
                    return False
                if reach2 > 0:
                    px, py = rest_x[j * nx + i], rest_y[j * nx + i]
                    for r in range(n):
                        dx, dy = v[2 * r] - px, v[2 * r + 1] - py
                        if dx * dx + dy * dy > reach2:
                            return False
            return True

        return is_valid

    def disconnection(self, start: np.ndarray, goal: np.ndarray) -> str | None:
        """Why the goal is cut off from the start in the free map (per robot, then the payload's
        centroid map), or None.

        Necessary, not sufficient: it turns an obviously unreachable goal into an instant failure
        instead of a search that runs out its budget.
        """
        t = self.terrain
        labels, _ = ndimage.label(~self.robot_blocked)
        for r in range(self.robots):
            js, is_ = t.nearest_index(start[r, 0], start[r, 1])
            jg, ig = t.nearest_index(goal[r, 0], goal[r, 1])
            if labels[js, is_] == 0 or labels[js, is_] != labels[jg, ig]:
                return (f"goal unreachable: robot {r}'s goal ({goal[r, 0]:.2f}, {goal[r, 1]:.2f}) is cut off "
                        "from its start by obstacles")
        if self.payload_blocked is not None:
            labels, _ = ndimage.label(~self.payload_blocked)
            (cs, cg) = start.mean(axis=0), goal.mean(axis=0)
            js, is_ = t.nearest_index(cs[0], cs[1])
            jg, ig = t.nearest_index(cg[0], cg[1])
            if labels[js, is_] != labels[jg, ig]:
                return ("goal unreachable for the payload: no passage wide enough for it "
                        f"({self.payload_radius_m:g} m radius) joins start and goal")
        return None


# --------------------------------------------------------------------------------------------
# OMPL


def available_algorithms() -> list[str]:
    """OMPL geometric planners that can be named in planner.algorithm."""
    from ompl import base as ob
    from ompl import geometric as og

    return sorted(name for name in dir(og) if isinstance(getattr(og, name), type)
                  and issubclass(getattr(og, name), ob.Planner) and name[0].isupper())


class SearchBudget:
    """OMPL's termination condition as a count of work: "stop" once `steps` are spent, where every evaluation that
    answered "go on" is a step and every validity check (counted in `checks[0]` by the checker) CHECK_STEPS.

    OMPL evaluates a condition made without a period inline, once per planner iteration (and per simplifier
    pass), and a seeded search makes the same checks, so it spends the same steps and finds the same path however
    busy the machine is. The wall clock is only a guard (`guard_deadline`, a time.perf_counter() value):
    `guard_hit` says it, not the budget, ended the search.
    """

    def __init__(self, steps: int, checks: list[int], guard_deadline: float = math.inf) -> None:
        self.steps, self.checks, self.guard_deadline = steps, checks, guard_deadline
        self.checks_before = checks[0]
        self.evaluations = 0
        self.guard_hit = False

    @property
    def used(self) -> int:
        return self.evaluations + CHECK_STEPS * (self.checks[0] - self.checks_before)

    def __call__(self) -> bool:
        if self.used >= self.steps:
            return True
        if time.perf_counter() > self.guard_deadline:
            self.guard_hit = True
            return True
        self.evaluations += 1
        return False


@dataclass
class _Solved:
    """What one OMPL search gave: the dense path (K, N, 2) or None, the planner's name, the steps spent and
    whether the wall-clock guard (not the budget) stopped it."""

    path: np.ndarray | None
    name: str
    steps: int
    guard_hit: bool


def _team_space_information(space: TeamSpace, settings: PlannerSettings):
    """OMPL's 2N-D team state space (bounded by the patch, projected on the team centroid) and its
    SpaceInformation with the team's validity checker; `checks` counts the checks for the budget."""
    from ompl import base as ob

    t, n = space.terrain, space.robots
    dim = 2 * n
    x_min, x_max, y_min, y_max = t.extent
    state_space = ob.RealVectorStateSpace(dim)
    bounds = ob.RealVectorBounds(dim)
    for r in range(n):
        bounds.setLow(2 * r, x_min)
        bounds.setHigh(2 * r, x_max)
        bounds.setLow(2 * r + 1, y_min)
        bounds.setHigh(2 * r + 1, y_max)
    state_space.setBounds(bounds)
    # The team centroid: a 2-D projection that means something for KPIECE's cells (paper's grid of
    # the patch), instead of a random linear one.
    matrix = np.zeros((2, dim), order="F")
    matrix[0, 0::2] = 1.0 / n
    matrix[1, 1::2] = 1.0 / n
    projection = ob.RealVectorLinearProjectionEvaluator(
        state_space, [settings.projection_cell_m, settings.projection_cell_m], matrix)
    state_space.registerDefaultProjection(projection)

    si = ob.SpaceInformation(state_space)
    # Check motions every `step` in team space (no robot moves farther between checks). Robots are
    # checked against obstacles inflated by their radius r, so between two checked positions the
    # robot's centre keeps at least sqrt(r^2 - step^2 / 4) (0.87 r at step = r) from any obstacle:
    # nothing is stepped over. A step of a robot radius needs 6 times fewer checks than half a cell.
    step = min(max(settings.robot_radius_m, 0.5 * t.cell_size_m), 0.5 * settings.max_hop_m)
    margin = step
    checks = [0]  # every validity check, counted for the budget
    si.setStateValidityChecker(space.make_checker(margin, checks))
    si.setStateValidityCheckingResolution(step / state_space.getMaximumExtent())
    si.setup()
    return state_space, si, projection, checks


def _solve_ompl(space: TeamSpace, start: np.ndarray, goal: np.ndarray, settings: PlannerSettings,
                budget_steps: int, seed: int, timings: dict[str, float], guard_deadline: float = math.inf,
                counts: dict[str, int] | None = None) -> _Solved:
    """Plan in the 2N-D team space within budget_steps (search and simplification together).

    Every OMPL object lives and dies inside this function (module globals leak at exit).
    """
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_NONE)  # OMPL's own chatter (and a harmless re-seed notice) off
    ou.RNG.setSeed(seed + 1)  # 0 is ignored by OMPL; every later RNG derives from this seed
    n, dim = space.robots, 2 * space.robots
    state_space, si, projection, checks = _team_space_information(space, settings)

    try:
        planner_class = getattr(og, settings.algorithm)
        if not (isinstance(planner_class, type) and issubclass(planner_class, ob.Planner)):
            raise AttributeError
    except AttributeError:
        raise UserError(f"planner.algorithm = {settings.algorithm!r}: not an OMPL geometric planner "
                        f"(e.g. {', '.join(available_algorithms()[:12])}, ...)") from None
    planner = planner_class(si)
    if hasattr(planner, "setRange"):
        planner.setRange(settings.range_m)
    if hasattr(planner, "setProjectionEvaluator"):
        planner.setProjectionEvaluator(projection)

    ss = og.SimpleSetup(si)
    ss.setPlanner(planner)
    s, g = state_space.allocState(), state_space.allocState()
    for k, value in enumerate(start.ravel()):
        s[k] = float(value)
    for k, value in enumerate(goal.ravel()):
        g[k] = float(value)
    ss.setStartAndGoalStates(s, g, 1e-9)
    counts = counts if counts is not None else {}
    began = time.perf_counter()
    search = SearchBudget(budget_steps, checks, guard_deadline)
    ss.solve(ob.PlannerTerminationCondition(search))  # no period: evaluated inline, so deterministic
    solved = time.perf_counter()
    timings["solve_s"] = timings.get("solve_s", 0.0) + solved - began
    counts["solve"] = counts.get("solve", 0) + search.used
    if not ss.haveExactSolutionPath():
        return _Solved(None, planner.getName(), search.used, search.guard_hit)
    path = ss.getSolutionPath()
    left = budget_steps - search.used
    simplify = SearchBudget(min(left, int(SIMPLIFY_SHARE * budget_steps)), checks, guard_deadline)
    if settings.simplify and simplify.steps > 0:
        og.PathSimplifier(si).simplify(path, ob.PlannerTerminationCondition(simplify))
    timings["simplify_s"] = timings.get("simplify_s", 0.0) + time.perf_counter() - solved
    counts["simplify"] = counts.get("simplify", 0) + simplify.used
    path.interpolate()  # to the checking resolution: exactly the states the checker has seen
    states = np.array([[state[k] for k in range(dim)] for state in path.getStates()])
    return _Solved(states.reshape(-1, n, 2), planner.getName(), search.used + simplify.used, simplify.guard_hit)


# --------------------------------------------------------------------------------------------
# Payload at rest (the lazy check) and hops


_PULL_CACHE: list = []  # [(weakref to a terrain, gravity, footprint, SurfacePull)]: queries on one terrain share it


def _surface_pull(terrain: Terrain, gravity_m_s2: float, footprint_m: float | None) -> SurfacePull:
    """Gravity's pull on the payload along the surface. footprint_m: averaged over the disk (docs/planning.md),
    smooth enough for the payload's rest to follow a path continuously; None: along the tangent plane of the
    relief under its centre, as the plant's contact puts it (`SurfacePull.of_contact`), which is where the
    flown payload comes to rest. A table costs about 0.1 s on a crater patch, so the last terrain's are kept
    (the terrain is not changed)."""
    for ref, g, f, pull in _PULL_CACHE:
        if ref() is terrain and g == gravity_m_s2 and f == footprint_m:
            return pull
    if footprint_m is None:
        pull = SurfacePull.of_contact(terrain, gravity_m_s2)
    else:
        pull = SurfacePull.of_terrain(terrain, gravity_m_s2, footprint_m)
    _PULL_CACHE[:] = [entry for entry in _PULL_CACHE if entry[0]() is terrain][-1:]
    _PULL_CACHE.append((weakref.ref(terrain), gravity_m_s2, footprint_m, pull))
    return pull


class PayloadStatics:
    """The payload at rest on one terrain: equilibria under a team configuration (by continuation along a
    path), the formations that put it where wanted, and the thrust a landing needs to hold."""

    def __init__(self, terrain: Terrain, payload: PayloadModel) -> None:
        self.payload = payload
        self.terrain = terrain
        self.constants = payload.constants()
        self.pull = _surface_pull(terrain, payload.gravity_m_s2, payload.radius_m)
        self.contact_pull = _surface_pull(terrain, payload.gravity_m_s2, None)
        self.nodes = node_positions_body(list(payload.attach_angles_deg), payload.radius_m)

    def rest(self, config: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, bool]:
        """(x, y, phi) where the payload rests under `config` (N x 2), from `guess`; and whether it converged."""
        x, y, phi, ok = payload_equilibrium(config, self.nodes, self.constants, self.pull, tuple(guess))
        return np.array([x, y, phi]), ok

    def guess(self, config: np.ndarray, near_m: tuple[float, float] | None = None) -> np.ndarray:
        """A starting point for `rest`: near_m (else the centroid less the formation's offset along the pull),
        with the orientation that best turns the rim nodes towards their robots."""
        centroid = config.mean(axis=0)
        if near_m is None:
            ax, ay = self.pull.at(float(centroid[0]), float(centroid[1]))[:2]
            norm = math.hypot(ax, ay)
            down = np.array([ax, ay]) / norm if norm > 1e-12 else np.array([0.0, -1.0])
            near_m = tuple(centroid + self.payload.offset_m * down)
        bearings = np.arctan2(config[:, 1] - near_m[1], config[:, 0] - near_m[0])
        turn = bearings - np.radians(self.payload.attach_angles_deg)
        return np.array([near_m[0], near_m[1], math.atan2(np.sin(turn).sum(), np.cos(turn).sum())])

    def settle(self, config: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, bool]:
        """Where the payload comes to rest on the ground itself (the plant's contact pull) under `config`, from
        its rest under the disk-averaged pull: on rough relief the two differ by tenths of a metre."""
        x, y, phi, ok = payload_equilibrium(config, self.nodes, self.constants, self.contact_pull, tuple(rest))
        return np.array([x, y, phi]), ok

    def formation(self, payload_xy: tuple[float, float], settled: bool = False) -> tuple[np.ndarray, float]:
        """Robots (N x 2) and heading (rad) that rest the payload at payload_xy under the disk-averaged pull (the
        kernel's `equilibrium_formation`, where the plant starts the robots); `settled`: shifted until the payload
        settles there on the ground itself (`settle`), to a millimetre, as a goal formation must."""
        robots, heading = equilibrium_formation(payload_xy, list(self.payload.attach_angles_deg),
                                                self.payload.radius_m, self.constants, self.pull)
        if not settled:
            return robots, heading
        wanted = np.asarray(payload_xy, dtype=float)[:2]

        def miss(team: np.ndarray) -> np.ndarray:
            rest, _ = self.rest(team, np.array([wanted[0], wanted[1], heading]))
            return wanted - self.settle(team, rest)[0][:2]

        newton = translate_team(robots, miss, 1e-3)  # as equilibrium_formation's, to a millimetre
        if newton.converged:
            return newton.robots, heading
        # Where the ground's small relief makes the settled rest jump with the team's position (Newton's finite
        # differences see the jumps), shift by half the miss at a time: the rest moves about as the team does.
        robots = best = newton.best
        best_miss = newton.best_miss
        for _ in range(40):
            here = miss(robots)
            if math.hypot(*here) < math.hypot(*best_miss):
                best, best_miss = robots, here
            if math.hypot(*here) < 1e-3:
                break
            robots = robots + 0.5 * here
        return best, heading

    def path(self, team_path: np.ndarray, first: np.ndarray) -> tuple[np.ndarray, int | None]:
        """The payload's rest (K x 3) at every state of team_path by continuation from `first` (the start's rest),
        and the index of the first state where the equilibrium did not converge (None)."""
        out = np.empty((len(team_path), 3))
        state, failed = np.asarray(first, dtype=float), None
        for k, config in enumerate(team_path):
            state, ok = self.rest(config, state)
            if not ok and failed is None:
                failed = k
            out[k] = state
        return out, failed

    def hold_need(self, config: np.ndarray, robot: int, state: np.ndarray, lift: bool = False) -> float:
        """Thrust (N) that robot needs to hold at its landing: its tether's pull with the payload at rest
        (`state`) plus its own weight along the surface. The payload settles within mu_v / (N k_t) (0.3 s
        for the paper's team) of a 1.5 s hop, so at landing it rests where the new configuration puts it."""
        x, y = float(config[robot, 0]), float(config[robot, 1])
        if self.terrain is not None and self.pull.has_heights:
            # As the flight software checks its landing (`fsw.hop.HopOptimizer.landing_hold_need`): the tether's
            # pull in 3-D plus the weight, less their part along the surface's normal at the robot (the rock's).
            force = tether_pulls(config, self.nodes, self.constants, tuple(state), self.pull)[robot]
            force = force - self.payload.robot_mass_kg * self.payload.gravity_m_s2 * self.terrain.true_vertical
            if lift:  # off the rock (a hop's NLP has no contact force): the whole pull
                return float(np.linalg.norm(force))
            normal = np.array(self.terrain.normal_at(x, y))
            return float(np.linalg.norm(force - float(force @ normal) * normal))
        pull = tether_pulls(config, self.nodes, self.constants, tuple(state))[robot]
        ax, ay = self.pull.at(x, y)[:2]
        return math.hypot(pull[0] + self.payload.robot_mass_kg * ax, pull[1] + self.payload.robot_mass_kg * ay)


def payload_collision(space: TeamSpace, payload_path: np.ndarray, payload: PayloadModel) -> int | None:
    """Index of the first payload position whose disk overlaps an obstacle or the map's edge, else None."""
    t = space.terrain
    j, i = t.nearest_index(payload_path[:, 0], payload_path[:, 1])
    x0, x1, y0, y1 = t.extent
    x, y = payload_path[:, 0], payload_path[:, 1]
    to_edge = np.minimum(np.minimum(x - x0, x1 - x), np.minimum(y - y0, y1 - y))  # the disk stays on the map
    bad = (space.clearance_m[j, i] < payload.radius_m) | (to_edge < payload.radius_m)
    hits = np.flatnonzero(bad)
    return int(hits[0]) if hits.size else None


class LandingNotHeld(Exception):
    """A landing the robot's thrust cannot hold even one checking step ahead (internal: plan_team re-plans)."""

    def __init__(self, robot: int, point: np.ndarray, need_n: float, limit_n: float, payload_xy: np.ndarray,
                 lift: bool = False):
        where = (f"hop to ({point[0]:.2f}, {point[1]:.2f}) needs {need_n:.1f} N off the rock" if lift else
                 f"landing at ({point[0]:.2f}, {point[1]:.2f}) needs {need_n:.1f} N to hold")
        super().__init__(f"robot {robot}'s {where} against its tether and gravity, over the {limit_n:.1f} N allowed "
                         "(planner landing_hold_fraction x robots.thrust_max_n)")
        self.payload_xy = payload_xy


@dataclass
class _Hops:
    landings: list[list[np.ndarray]]
    order: list[tuple[int, int]]
    worst_need_n: float = 0.0


def discretise_hops(space: TeamSpace, team_path: np.ndarray, max_hop_m: float,
                    statics: PayloadStatics | None = None, first_rest: np.ndarray | None = None,
                    limit_n: float = math.inf) -> tuple[list[np.ndarray], list[tuple[int, int]], float]:
    """Cut the team path into rounds where each robot hops at most max_hop_m, one robot at a time.

    A round takes the team from path state c to the farthest state e that keeps every robot's hop
    within max_hop_m, every intermediate configuration (some robots at e, the rest at c) on free
    ground and within the separation bounds, and (with `statics`) every landing within `limit_n` of thrust
    against its tether, the payload resting where each configuration puts it; the robots go leader-first or
    trailer-first, whichever holds. Returns landings, hop order and the largest thrust a landing needs.
    Raises LandingNotHeld where even one checking step cannot be held.
    """
    n = team_path.shape[1]
    hops = _Hops([[team_path[0, r]] for r in range(n)], [])
    state = None if statics is None else np.asarray(first_rest, dtype=float)
    c, last = 0, len(team_path) - 1
    while c < last:
        travel = np.linalg.norm(team_path[c + 1:] - team_path[c], axis=2)  # (K - c - 1, N)
        too_far = np.flatnonzero((travel > max_hop_m).any(axis=1))
        e = max(c + (int(too_far[0]) if too_far.size else last - c), c + 1)
        while True:
            found = _round_order(space, team_path[c], team_path[e], statics, state, limit_n)
            if not isinstance(found, tuple) and found is not None and e == c + 1:
                raise found  # one checking step that cannot be held: plan_team re-plans around it
            if isinstance(found, tuple) or e == c + 1:
                break
            e = c + max(1, (e - c) // 2)
        if found is None:  # one checking step apart: within the planner's separation margin
            sequence, rests = list(range(n)), [state] * n
        else:
            sequence, rests = found
        for r, rest in zip(sequence, rests, strict=True):
            if np.linalg.norm(team_path[e, r] - hops.landings[r][-1]) > 1e-9:
                hops.landings[r].append(team_path[e, r])
                hops.order.append((r, len(hops.landings[r]) - 1))
                if statics is not None:
                    config = np.array([hops.landings[i][-1] for i in range(n)])
                    hops.worst_need_n = max(hops.worst_need_n, statics.hold_need(config, r, rest))
        state = rests[-1] if statics is not None else None
        c = e
    return [np.array(points) for points in hops.landings], hops.order, hops.worst_need_n


def _round_order(space: TeamSpace, here: np.ndarray, there: np.ndarray, statics: PayloadStatics | None,
                 state: np.ndarray | None, limit_n: float):
    """(robot order, payload rest after each landing) of a round that holds, else None (separation or
    ground) or the LandingNotHeld of the last order tried (thrust)."""
    n = len(here)
    direction = (there - here).mean(axis=0)
    progress = here @ direction
    result = None
    orders = [list(np.argsort(-progress)), list(np.argsort(progress))]
    if statics is not None and n <= 4:  # the others too: which tether takes the load depends on who moved first
        orders += [list(p) for p in itertools.permutations(range(n)) if list(p) not in orders]
    for sequence in orders:
        config, rests, rest, ok = here.copy(), [], state, True
        for position, r in enumerate(sequence):
            # The thrust holds the robot from its release (on a terrain) to its landing: off the rock (the whole
            # pull, as the hop's NLP has no contact) at the lift-off with the payload where it rests now and at
            # touchdown with the payload where it will rest (`fsw.hop.HopOptimizer.solve`'s node at landing), and
            # on the rock once the payload has settled.
            needs = [] if statics is None else [statics.hold_need(config, int(r), rest, lift=True)]
            config[r] = there[r]
            if position < n - 1 and not (space.robots_free(config) and space.separation_ok(config)):
                ok = False
                break
            if statics is not None:
                rest, _ = statics.rest(config, rest)
                needs.append(statics.hold_need(config, int(r), rest, lift=True))
                need = statics.hold_need(config, int(r), rest)
                if need > limit_n:
                    result, ok = LandingNotHeld(int(r), there[r], need, limit_n, rest[:2]), False
                    break
                if max(needs) > limit_n:  # the same margin for the hop's feedback and its lift-off's kick
                    result, ok = LandingNotHeld(int(r), there[r], max(needs), limit_n, rest[:2], lift=True), False
                    break
            rests.append(rest)
        if ok:
            return [int(r) for r in sequence], rests
    return result


# --------------------------------------------------------------------------------------------
# The planning loop


def plan_team(terrain: Terrain, start: np.ndarray, goal: np.ndarray, settings: PlannerSettings,
              payload: PayloadModel | None = None,
              payload_start_m: tuple[float, float] | None = None,
              payload_goal_m: tuple[float, float] | None = None) -> TeamPlan:
    """Plan the team from start to goal ((N, 2) robot positions) with the payload resting under it.

    payload_start_m / payload_goal_m: where the payload should rest at the ends (the misses are reported) and
    where its equilibrium is sought from. Raises UserError for a start or goal that is off the map, on an
    obstacle, breaks the separation bounds or rests the payload on an obstacle or over the map's edge (all
    before any search), and PlanningFailed when no acceptable plan is found: no team path, or the payload
    colliding, jumping or a landing that cannot be held after payload_retries re-plans, or the search budget
    used up (or the wall-clock guard time_limit_s reached first, said apart).
    """
    payload = payload or PayloadModel()
    start, goal = _points("start", start, (-1, 2)), _points("goal", goal, (-1, 2))
    if goal.shape != start.shape or len(start) == 0:
        raise PlannerInputError(f"start {start.shape} and goal {goal.shape}: both must be N x 2 robot positions")
    if len(payload.attach_angles_deg) != len(start):
        raise PlannerInputError(f"attach_angles_deg = {list(payload.attach_angles_deg)}: one per robot "
                                f"({len(start)})")
    wanted = [None if given is None else tuple(_points(name, given, (2,)))
              for name, given in (("payload_start_m", payload_start_m), ("payload_goal_m", payload_goal_m))]
    statics = PayloadStatics(terrain, payload)
    space = TeamSpace(terrain, len(start), settings, payload, statics.pull)
    rests = []
    limit_n = settings.landing_hold_fraction * payload.thrust_max_n
    for what, config, near in (("start", start, wanted[0]), ("goal", goal, wanted[1])):
        if not bool(space.robots_free(config) and space.separation_ok(config)):
            raise UserError(space.explain_invalid(config, what))
        rests.append(_endpoint_rest(space, statics, config, near, what))
        for robot in range(len(config)):
            need = statics.hold_need(config, robot, rests[-1])
            if need > limit_n:
                raise PlanningFailed(f"{what}: robot {robot} needs {need:.1f} N to hold at its {what} against its "
                                     f"tether and gravity, over the {limit_n:.1f} N allowed (planner "
                                     "landing_hold_fraction x robots.thrust_max_n)")
    space.admit_endpoints([start, goal])
    cut = space.disconnection(start, goal)
    if cut is not None:
        raise PlanningFailed(cut)
    search = _Search(space, statics, settings, start, goal, rests[0])
    team_path, payload_states, hops = search.run()
    # The path ends where the payload settles on the ground itself, having come the plan's way (what the flown
    # payload's goal error is); it starts at the disk-averaged rest under the formation the plant starts the
    # robots in (`craterhaul.statics.initial_robot_positions`).
    payload_states[-1] = _settled_along(statics, hops[0], hops[1], payload_states[0])
    misses = [None if given is None else float(np.hypot(*(point[:2] - np.asarray(given))))
              for given, point in zip(wanted, (payload_states[0], payload_states[-1]), strict=True)]
    return TeamPlan(team_path=team_path, landings=hops[0], hop_order=hops[1], payload_path=payload_states[:, :2],
                    planner=search.name, planning_time_s=time.perf_counter() - search.began,
                    attempts=search.attempts, max_hop_m=settings.max_hop_m,
                    blocked_regions=list(space.blocked_regions), timings=search.timings, steps=search.steps,
                    payload_start_miss_m=misses[0], payload_goal_miss_m=misses[1],
                    payload_heading_deg=np.degrees(payload_states[:, 2]),
                    payload_max_jump_m=_largest_jump(payload_states), landing_hold_n=hops[2],
                    thrust_limit_n=search.limit_n)


def _settled_along(statics: PayloadStatics, landings: list[np.ndarray], order: list[tuple[int, int]],
                   first: np.ndarray) -> np.ndarray:
    """Where the payload comes to rest on the ground itself (`PayloadStatics.settle`) after the plan's last hop,
    followed landing by landing from the start (continuation). On rough relief the point-contact pull has rests
    side by side under one formation, and the flown payload ends in the one it comes to first: on crater queries a
    settle from the disk-averaged rest said 0.06-0.18 m from the goal where flights ended 0.28-0.56 m off, and
    this says 0.26-0.46 m. Newton's last iterate stands where it does not converge to 1e-9 m: the contact pull is
    bilinear per cell, and a rest on a cell's edge makes its steps alternate there, micrometres apart."""
    config = np.array([points[0] for points in landings], dtype=float)
    state, _ = statics.settle(config, first)
    for robot, index in order:
        config[robot] = landings[robot][index]
        state, _ = statics.settle(config, state)
    return state


def _largest_jump(states: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(states[:, :2], axis=0), axis=1).max()) if len(states) > 1 else 0.0


def _endpoint_rest(space: TeamSpace, statics: PayloadStatics, config: np.ndarray,
                   near: tuple[float, float] | None, what: str) -> np.ndarray:
    """The payload's rest under an endpoint formation, refused (UserError) where it is off the map or on an
    obstacle: checked before any search."""
    rest, ok = statics.rest(config, statics.guess(config, near))
    x, y = float(rest[0]), float(rest[1])
    if not ok:
        raise UserError(f"{what}: the payload finds no rest under the {what} formation near ({x:.2f}, {y:.2f})")
    hit = payload_collision(space, rest[None, :2], statics.payload)
    if hit is not None:
        raise UserError(f"{what}: the payload resting at ({x:.2f}, {y:.2f}) under the {what} formation overlaps "
                        f"an obstacle or the map's edge (radius {statics.payload.radius_m:g} m)")
    return rest


class _Search:
    """The planning loop: search a team path, rest the payload along it, cut it into hops the robots can
    hold; where the payload collides, jumps or a landing cannot be held, block that region and search again."""

    def __init__(self, space: TeamSpace, statics: PayloadStatics, settings: PlannerSettings, start: np.ndarray,
                 goal: np.ndarray, first_rest: np.ndarray) -> None:
        self.space, self.statics, self.settings = space, statics, settings
        self.start, self.goal, self.first_rest = start, goal, first_rest
        self.limit_n = settings.landing_hold_fraction * statics.payload.thrust_max_n
        self.began = time.perf_counter()
        self.guard_deadline = self.began + settings.time_limit_s  # the wall-clock guard, not the budget
        self.steps_left = settings.search_budget
        self.attempts, self.paths_found, self.troubles = 0, 0, 0
        self.timings: dict[str, float] = {}
        self.steps: dict[str, int] = {}
        self.name = settings.algorithm
        self.last_trouble = ""

    def run(self):
        s = self.settings
        while True:
            self.attempts += 1
            if self.steps_left <= 0:
                raise PlanningFailed(self._summary(f"planner.search_budget = {s.search_budget} steps used up"))
            # A re-plan around blocked regions gets a share of the budget: if the last region cut the way
            # off, it is dropped and the rest of the budget goes to a fresh seed without it.
            share = min(self.steps_left, max(1, int(REPLAN_SHARE * s.search_budget))) if self.space.blocked_regions \
                else self.steps_left
            solved = _solve_ompl(self.space, self.start, self.goal, s, share, s.seed + self.attempts - 1,
                                 self.timings, self.guard_deadline, self.steps)
            self.steps_left -= solved.steps
            self.name = solved.name
            if solved.guard_hit:
                raise PlanningFailed(self._summary(
                    f"no path for the team accepted before the wall-clock guard planner.time_limit_s = "
                    f"{s.time_limit_s:g} s (machine too slow or busy; planner.search_budget = {s.search_budget} "
                    "steps not used up)"))
            team_path = solved.path
            if team_path is None:
                if self.space.blocked_regions and self.steps_left > 0:
                    self.space.unblock_last()
                    continue
                if self.paths_found == 0:
                    raise PlanningFailed(f"no path for the team within planner.search_budget = {s.search_budget} "
                                         f"steps ({s.algorithm}): goal unreachable or too tight")
                raise PlanningFailed(self._summary("no path for the team around the blocked regions"))
            self.paths_found += 1
            team_path[0], team_path[-1] = self.start, self.goal
            found = self._check(team_path)
            if len(found) == 2:
                where, self.last_trouble = found
                self.troubles += 1
                if self.troubles > s.payload_retries:
                    raise PlanningFailed(self._summary(f"planner.payload_retries = {s.payload_retries} used up"))
                self.space.block_payload_region(where, [self.start.mean(axis=0), self.goal.mean(axis=0)])
                continue
            return found

    def _check(self, team_path: np.ndarray):
        """(team path, payload states, hops) when the plan is acceptable, else (where, what went wrong)."""
        states, failed = self.statics.path(team_path, self.first_rest)
        if failed is not None:
            x, y = states[failed, :2]
            return states[failed, :2], f"the payload found no rest at ({x:.2f}, {y:.2f})"
        hit = payload_collision(self.space, states[:, :2], self.statics.payload)
        if hit is not None:
            return states[hit, :2], f"the payload collided at ({states[hit, 0]:.2f}, {states[hit, 1]:.2f})"
        jumps = np.linalg.norm(np.diff(states[:, :2], axis=0), axis=1)
        if len(jumps) and jumps.max() >= self.settings.max_hop_m:
            k = int(np.argmax(jumps))
            return states[k, :2], (f"the payload jumped {jumps[k]:.2f} m at ({states[k, 0]:.2f}, "
                                       f"{states[k, 1]:.2f}), not below the hop length {self.settings.max_hop_m:g} m")
        try:
            hops = discretise_hops(self.space, team_path, self.settings.max_hop_m, self.statics, self.first_rest,
                                   self.limit_n)
        except LandingNotHeld as trouble:
            return trouble.payload_xy, str(trouble)
        return team_path, states, hops

    def _summary(self, why: str) -> str:
        troubles = f"; last: {self.last_trouble}" if self.last_trouble else ""
        return (f"{why}: the team found {self.paths_found} path(s) in {self.attempts} search(es), "
                f"{self.troubles} rejected{troubles}")


# --------------------------------------------------------------------------------------------
# From a profile


def settings_from_profile(profile: Profile) -> PlannerSettings:
    p = profile.planner
    return PlannerSettings(algorithm=p.algorithm, time_limit_s=p.time_limit_s, search_budget=p.search_budget,
                           range_m=p.range_m,
                           projection_cell_m=p.projection_cell_m, max_separation_m=p.max_separation_m,
                           min_spacing_m=p.min_spacing_m, max_hop_m=p.max_hop_m,
                           payload_retries=p.payload_retries, simplify=p.simplify,
                           robot_radius_m=profile.robots.radius_m,
                           seed=p.seed or profile.mission.seed,
                           payload_proxy=p.payload_proxy)


def team_endpoints(profile: Profile, terrain: Terrain | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Start and goal robot positions: planner.start_m / goal_m, or the formations that rest the payload at
    payload.start / goal on the terrain (turned to face the local pull; the plane's `formation_slots` there), the
    goal's where the payload settles on the ground itself (`PayloadStatics.formation(settled=True)`)."""
    statics = None
    out = []
    for key, payload_key in (("start_m", "start"), ("goal_m", "goal")):
        given = getattr(profile.planner, key)
        if given:
            if len(given) != profile.robots.count or any(len(p) != 2 for p in given):
                raise UserError(f"planner.{key} = {given!r}: needs {profile.robots.count} [x, y] pairs "
                                "(robots.count)")
            out.append(np.array(given, dtype=float))
            continue
        if statics is None:
            from craterhaul.terrain import terrain_from_profile

            statics = PayloadStatics(terrain if terrain is not None else terrain_from_profile(profile),
                                     payload_from_profile(profile))
        out.append(statics.formation(tuple(getattr(profile.payload, payload_key)[:2]), settled=key == "goal_m")[0])
    return out[0], out[1]


def payload_from_profile(profile: Profile) -> PayloadModel:
    reach = profile.payload.radius_m + profile.tether.rest_length_m
    # Mean advance of the team: one hop of each robot per gait round (hop, then settle).
    speed = profile.planner.max_hop_m / (profile.robots.count * (profile.hop.duration_s + profile.hop.settle_s))
    return PayloadModel(radius_m=profile.payload.radius_m,
                        offset_m=payload_offset(reach, profile.robots.attach_angles_deg),
                        mass_kg=profile.payload.mass_kg, gravity_m_s2=profile.environment.gravity_m_s2,
                        friction_n_s_m=profile.payload.friction_n_s_m, team_speed_m_s=speed,
                        tether_stiffness_n_m=profile.tether.stiffness_n_m, rest_length_m=profile.tether.rest_length_m,
                        attach_angles_deg=tuple(profile.robots.attach_angles_deg),
                        torsion_stiffness_n_m_rad=profile.payload.torsion_stiffness_n_m_rad,
                        robot_mass_kg=profile.robots.mass_kg,
                        thrust_max_n=profile.robots.thrust_max_n)


def plan_from_profile(profile: Profile) -> tuple[Terrain, TeamPlan]:
    """Build the terrain and plan the profile's traverse: the payload rests at payload.start and goal."""
    from craterhaul.terrain import terrain_from_profile

    terrain = terrain_from_profile(profile)
    start, goal = team_endpoints(profile, terrain)
    plan = plan_team(terrain, start, goal, settings_from_profile(profile), payload_from_profile(profile),
                     tuple(profile.payload.start[:2]), tuple(profile.payload.goal[:2]))
    tolerance = profile.mission.goal_tolerance_m
    if plan.payload_goal_miss_m > tolerance:
        # Rough ground has no rest for the payload near some points under any nearby formation: a plan that ends
        # beyond the tolerance is no plan (flown, its payload missed the goal by as much).
        raise PlanningFailed(f"goal: the payload settles {plan.payload_goal_miss_m:.2f} m from payload.goal on the "
                             "ground under the goal formation, come the plan's way, over mission.goal_tolerance_m = "
                             f"{tolerance:g}")
    return terrain, plan
