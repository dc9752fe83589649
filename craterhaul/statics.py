"""Static equilibrium of the team: where robots must grip so the payload rests where we want.

With the payload at rest, viscous friction (eq. 4) vanishes, so the tethers alone hold the
payload against the slope: sum_i k_t e_i u_i = -M f_g (tangential part), e_i the stretch of
tether i and u_i its direction. The formation puts every robot radially outward from its node,
which makes the tethers' torques vanish, and picks the least-norm non-negative stretches.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from craterhaul.model import PhysicalConstants


def node_positions_body(attach_angles_deg: list[float] | np.ndarray, radius: float) -> np.ndarray:
    """p_i: the tether nodes on the payload rim in the body frame, (N x 2); the radius finite and > 0 (a node at
    the centre has no direction for its robot to stand out along, a negative radius turns every node about)."""
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius = {radius!r}: must be a finite number of metres > 0")
    angles = np.radians(np.asarray(attach_angles_deg, dtype=float))
    if not np.isfinite(angles).all():
        raise ValueError(f"attach_angles_deg = {np.asarray(attach_angles_deg).tolist()!r}: every angle must be finite")
    return radius * np.column_stack([np.cos(angles), np.sin(angles)])


def rest_penetration(mass: float, constants: PhysicalConstants) -> float:
    """delta at rest under the normal weight: k_c delta^1.5 = m g cos(theta)."""
    if not (math.isfinite(mass) and mass > 0):  # a negative weight has no rest: the power turns it to NaN
        raise ValueError(f"mass = {mass!r}: must be a finite number of kg > 0")
    normal_weight = mass * constants.gravity * np.cos(constants.slope)
    return float((normal_weight / constants.contact_stiffness) ** (2.0 / 3.0))


def equilibrium_stretches(nodes: np.ndarray, constants: PhysicalConstants, active: np.ndarray | None = None,
                          pull: np.ndarray | None = None) -> np.ndarray:
    """Least-norm non-negative tether stretches e_i that hold the payload still on the slope.

    pull: gravity along the surface at the payload per unit mass (xy, m/s^2); default the plane's f_g[:2].
    Tethers that cannot hold it (none pulls up the slope) get the stretches that leave the least unbalanced
    (`unbalanced_pull` says how much): the optimizer scores such formations, it does not refuse them.
    """
    directions = _directions("nodes", nodes)
    if not constants.tether_stiffness > 0:
        raise ValueError(f"tether_stiffness = {constants.tether_stiffness!r}: a tether of no stiffness holds "
                         "nothing; must be > 0")
    if active is not None:
        directions = directions * np.asarray(active, dtype=float)[:, None]
    gravity = constants.gravity_vector[:2] if pull is None else np.asarray(pull, dtype=float)
    load = -constants.payload_mass * gravity / constants.tether_stiffness
    scale = float(np.linalg.norm(load))
    if scale == 0.0:  # a level plane: nothing to hold
        return np.zeros(len(nodes))
    regularisation = 1e-6
    matrix = np.vstack([directions.T, np.sqrt(regularisation) * np.eye(len(nodes))])
    # Solved for e / |load| (the same minimiser: the problem is linear in the load): lsq_linear's tolerances are
    # absolute, and a load of 1e-4 m (a light payload on stiff tethers at 1 deg) was left 1.4e-3 unbalanced.
    target = np.concatenate([load / scale, np.zeros(len(nodes))])
    from scipy.optimize import lsq_linear  # here, not at the top: scipy.optimize costs 0.3 s to import

    return lsq_linear(matrix, target, bounds=(0.0, np.inf)).x * scale


def _directions(name: str, nodes: np.ndarray) -> np.ndarray:
    """Each node's unit direction from the payload's centre; ValueError for a node at the centre (or not finite)."""
    nodes = np.asarray(nodes, dtype=float)
    lengths = np.linalg.norm(nodes, axis=1, keepdims=True) if nodes.size else np.zeros((len(nodes), 1))
    bad = ~(np.isfinite(lengths[:, 0]) & (lengths[:, 0] > 0))
    if bad.any():
        first = int(np.argmax(bad))
        raise ValueError(f"{name}[{first}] = {nodes[first].tolist()!r}: a tether node must lie off the payload's "
                         "centre (finite, at a radius > 0)")
    return nodes / lengths


# The fraction of the payload's weight along the slope that `equilibrium_stretches` may leave unbalanced on a team
# that can hold it: the regularisation's bias and lsq_linear's tolerance (up to 1.6e-5 in 5,000 random teams
# pulling up the slope). A team that cannot hold it leaves about all of it ([0, 180, 0]: 1.0).
BALANCE_TOLERANCE = 1e-3


def unbalanced_pull(nodes: np.ndarray, constants: PhysicalConstants, stretches: np.ndarray | None = None,
                    pull: np.ndarray | None = None) -> float:
    """The payload's weight along the surface (N) the tethers at `stretches` (default: `equilibrium_stretches`)
    leave unbalanced: 0 where they hold it, the whole weight where none pulls up the slope."""
    if stretches is None:
        stretches = equilibrium_stretches(nodes, constants, pull=pull)
    gravity = constants.gravity_vector[:2] if pull is None else np.asarray(pull, dtype=float)
    held = constants.tether_stiffness * (np.asarray(stretches, dtype=float) @ _directions("nodes", nodes))
    return float(np.linalg.norm(held + constants.payload_mass * gravity))


def formation_slots(payload_xy: np.ndarray, nodes: np.ndarray, constants: PhysicalConstants,
                    stretches: np.ndarray | None = None, pull: np.ndarray | None = None) -> np.ndarray:
    """Where each robot grips (N x 2) so that a payload at `payload_xy` is in equilibrium (nodes as turned by
    phi; pull as in `equilibrium_stretches`)."""
    if stretches is None:
        stretches = equilibrium_stretches(nodes, constants, pull=pull)
    directions = _directions("nodes", nodes)
    payload_xy = np.asarray(payload_xy, dtype=float)[:2]
    if not np.isfinite(payload_xy).all():
        raise ValueError(f"payload_xy = {payload_xy.tolist()!r}: must be finite")
    reach = constants.tether_rest_length + stretches
    return payload_xy + nodes + reach[:, None] * directions


def initial_robot_positions(profile, terrain=None) -> np.ndarray:
    """Where every robot starts (N x 3): gripped at its slot around the payload's start, resting on the plane.

    The plant places the robots here and each robot's flight software starts its estimate here. With a
    (slope-frame) terrain, the slots are `equilibrium_formation`'s, the planner's start formation (the pull
    averaged over the payload's disk); z stays the plane's rest penetration (the plant seats bodies on the
    local normal). Without `terrain`, a profile whose [terrain] is not the plane uses its own terrain
    (`terrain_from_profile`), so every caller starts the team where the planner's plan starts; a plane profile
    gets the plane's slots to the bit, as does a plane terrain.
    """
    constants = PhysicalConstants.from_profile(profile)
    nodes = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m)
    if terrain is None and profile.terrain.model != "plane":
        from craterhaul.terrain import terrain_from_profile  # here: statics is imported by terrain's users

        terrain = terrain_from_profile(profile)
    if terrain is None:
        slots = formation_slots(np.asarray(profile.payload.start)[:2], nodes, constants)
    else:
        slots = _terrain_start_slots(terrain, tuple(float(v) for v in profile.payload.start[:2]),
                                     tuple(profile.robots.attach_angles_deg), profile.payload.radius_m, constants)
    height = -rest_penetration(constants.robot_mass, constants)
    return np.column_stack([slots, np.full(len(nodes), height)])


_START_SLOTS: list[tuple[object, tuple, np.ndarray]] = []  # [(terrain, its query, slots)]: the last few


def _terrain_start_slots(terrain, payload_xy: tuple[float, float], attach_angles_deg: tuple[float, ...],
                         radius: float, constants: PhysicalConstants) -> np.ndarray:
    """`equilibrium_formation`'s robots on `terrain` (the disk-averaged pull), kept for the last few queries:
    the plant, every robot's belief and the ground ask for the same start, each formation costs tenths of a
    second on a crater patch."""
    query = (payload_xy, attach_angles_deg, radius, repr(constants))
    for known, asked, slots in _START_SLOTS:
        if known is terrain and asked == query:
            return slots.copy()
    pull = SurfacePull.of_terrain(terrain, constants.gravity, radius)
    slots, _ = equilibrium_formation(np.asarray(payload_xy), list(attach_angles_deg), radius, constants, pull)
    _START_SLOTS[:] = _START_SLOTS[-3:]
    _START_SLOTS.append((terrain, query, slots))
    return slots.copy()


# --------------------------------------------------------------------------------------------
# The payload's equilibrium under given robots, on a plane or on a terrain (the planner's payload)


class SurfacePull:
    """Gravity's pull along a surface on a unit mass (m/s^2, slope-frame xy) and its derivatives, anywhere.

    From `Terrain.downslope` (unit gravity projected on the tangent plane) on the grid's nodes, times g,
    interpolated bilinearly (so continuous along any path) with a scalar lookup of a few microseconds, which the
    equilibrium's Newton steps call many times per path point. `plane` gives the paper's constant f_g[:2].
    `heights`: the relief on the same nodes (the terrain's own, never averaged), so the equilibrium can take
    each tether's length in 3-D, from its robot on the ground to its node at the payload's height, as the plant
    does; None (the plane's): tethers in the slope frame's xy.
    """

    def __init__(self, pull_x: np.ndarray, pull_y: np.ndarray, origin_m: tuple[float, float], cell_m: float,
                 heights: np.ndarray | None = None) -> None:
        d_x = np.gradient(pull_x, cell_m)  # (d/dy, d/dx)
        d_y = np.gradient(pull_y, cell_m)
        table = np.stack([pull_x, pull_y, d_x[1], d_x[0], d_y[1], d_y[0]], axis=-1)
        self._ny, self._nx = pull_x.shape
        self.pull_x, self.pull_y = pull_x, pull_y  # on the nodes
        self._table = table.ravel().tolist()
        self._origin = (float(origin_m[0]), float(origin_m[1]))
        self._inverse_cell = 1.0 / cell_m
        self.has_heights = heights is not None and bool(np.any(heights))  # a plane's zeros: tethers in xy
        self._heights = np.asarray(heights, dtype=float).ravel().tolist() if self.has_heights else None

    @classmethod
    def of_terrain(cls, terrain, gravity_m_s2: float, footprint_m: float = 0.0) -> SurfacePull:
        """footprint_m > 0: the pull averaged over a body that rests on that much ground (a Gaussian of
        sigma footprint_m / 2), so a 2 m disk does not feel 0.3 m ridges; a plane's pull is unchanged."""
        xs, ys = terrain.node_coordinates()
        down = terrain.downslope(*np.meshgrid(xs, ys)) * gravity_m_s2
        pull_x, pull_y = down[..., 0], down[..., 1]
        if footprint_m > 0:
            from scipy import ndimage

            sigma = 0.5 * footprint_m / terrain.cell_size_m
            pull_x = ndimage.gaussian_filter(pull_x, sigma, mode="nearest")
            pull_y = ndimage.gaussian_filter(pull_y, sigma, mode="nearest")
        return cls(pull_x, pull_y, terrain.origin_m, terrain.cell_size_m, terrain.filled_heights)

    @classmethod
    def of_contact(cls, terrain, gravity_m_s2: float) -> SurfacePull:
        """The pull along the tangent plane of the relief under a point (`Terrain.surface_normal`, the unsmoothed
        gradient the plant's contact uses): where a payload resting on the ground itself comes to rest."""
        normal = terrain.surface_normal(*np.meshgrid(*terrain.node_coordinates()))
        down = -terrain.true_vertical
        along = gravity_m_s2 * (down - (normal @ down)[..., None] * normal)
        return cls(along[..., 0], along[..., 1], terrain.origin_m, terrain.cell_size_m, terrain.filled_heights)

    @classmethod
    def plane(cls, constants: PhysicalConstants) -> SurfacePull:
        g = constants.gravity_vector
        return cls(np.full((2, 2), g[0]), np.full((2, 2), g[1]), (0.0, 0.0), 1e6)

    def at(self, x: float, y: float) -> tuple[float, float, float, float, float, float]:
        """(pull_x, pull_y, dpull_x/dx, dpull_x/dy, dpull_y/dx, dpull_y/dy) at (x, y); the edge's beyond the grid."""
        nx, ny = self._nx, self._ny
        fi = min(max((x - self._origin[0]) * self._inverse_cell, 0.0), nx - 1.0)
        fj = min(max((y - self._origin[1]) * self._inverse_cell, 0.0), ny - 1.0)
        i, j = min(int(fi), nx - 2), min(int(fj), ny - 2)
        u, v = fi - i, fj - j
        t, k, row = self._table, 6 * (j * nx + i), 6 * nx
        w00, w10, w01, w11 = (1 - u) * (1 - v), u * (1 - v), (1 - u) * v, u * v
        return tuple(w00 * t[k + m] + w10 * t[k + 6 + m] + w01 * t[k + row + m] + w11 * t[k + row + 6 + m]
                     for m in range(6))

    def height(self, x: float, y: float) -> float:
        """The relief at (x, y), bilinear as `Terrain.height` (the edge's beyond the grid); 0 without heights."""
        if self._heights is None:
            return 0.0
        nx, ny = self._nx, self._ny
        fi = min(max((x - self._origin[0]) * self._inverse_cell, 0.0), nx - 1.0)
        fj = min(max((y - self._origin[1]) * self._inverse_cell, 0.0), ny - 1.0)
        i, j = min(int(fi), nx - 2), min(int(fj), ny - 2)
        u, v = fi - i, fj - j
        h, k = self._heights, j * nx + i
        return (1 - u) * (1 - v) * h[k] + u * (1 - v) * h[k + 1] + (1 - u) * v * h[k + nx] + u * v * h[k + nx + 1]


def _tether_terms(robots, nodes, x: float, y: float, phi: float, stiffness: float, rest: float,
                  rises: list[float] | None = None):
    """Energy gradient (x, y, phi) and Hessian of the N tethers (eq. 2's springs, slack when short). `rises`: each
    node's height over its robot (the tethers' lengths in 3-D, the rises held fixed for the derivatives)."""
    c, s = math.cos(phi), math.sin(phi)
    gx = gy = gp = 0.0
    hxx = hxy = hyy = hxp = hyp = hpp = 0.0
    for i, ((rx, ry), (px, py)) in enumerate(zip(robots, nodes, strict=True)):
        qx, qy = c * px - s * py, s * px + c * py  # A(phi) p_i
        lx, ly = x + qx - rx, y + qy - ry  # l_i: from the robot to its node
        length = math.hypot(lx, ly) if rises is None else math.sqrt(lx * lx + ly * ly + rises[i] * rises[i])
        stretch = length - rest
        if stretch <= 0.0 or length < 1e-12:
            continue
        ux, uy = lx / length, ly / length
        tx, ty = -qy, qx  # d(A p)/dphi
        f = stiffness * stretch
        gx += f * ux
        gy += f * uy
        gp += f * (ux * tx + uy * ty)
        ratio = stretch / length  # K = k (u u^T + (e / |l|) (I - u u^T))
        kxx = stiffness * (ux * ux + ratio * (1 - ux * ux))
        kyy = stiffness * (uy * uy + ratio * (1 - uy * uy))
        kxy = stiffness * (1 - ratio) * ux * uy
        ktx, kty = kxx * tx + kxy * ty, kxy * tx + kyy * ty
        hxx += kxx
        hxy += kxy
        hyy += kyy
        hxp += ktx
        hyp += kty
        hpp += tx * ktx + ty * kty - f * (ux * qx + uy * qy)
    return (gx, gy, gp), (hxx, hxy, hyy, hxp, hyp, hpp)


def _newton_step(h: tuple[float, ...], g: tuple[float, float, float]) -> tuple[float, float, float]:
    """-H^-1 g by a 3 x 3 Cholesky in plain floats (numpy's calls cost more than the solve), H shifted
    by a growing multiple of I until positive, so the step always descends."""
    hxx, hxy, hyy, hxp, hyp, hpp = h
    shift = 0.0
    size = abs(hxx) + abs(hyy) + abs(hpp) + 1e-9
    for _ in range(60):
        a, d, f = hxx + shift, hyy + shift, hpp + shift
        if a > 0:
            l11 = math.sqrt(a)
            l21, l31 = hxy / l11, hxp / l11
            m22 = d - l21 * l21
            if m22 > 0:
                l22 = math.sqrt(m22)
                l32 = (hyp - l31 * l21) / l22
                m33 = f - l31 * l31 - l32 * l32
                if m33 > 1e-12 * size:
                    l33 = math.sqrt(m33)
                    z1 = -g[0] / l11
                    z2 = (-g[1] - l21 * z1) / l22
                    z3 = (-g[2] - l31 * z1 - l32 * z2) / l33
                    s3 = z3 / l33
                    s2 = (z2 - l32 * s3) / l22
                    return (z1 - l21 * s2 - l31 * s3) / l11, s2, s3
        shift = max(2.0 * shift, 1e-3 * size)
    return -g[0] / size, -g[1] / size, -g[2] / size


def payload_equilibrium(robots_xy, nodes_body: np.ndarray, constants: PhysicalConstants, pull: SurfacePull,
                        guess: tuple[float, float, float], tolerance_m: float = 1e-9,
                        iterations: int = 60) -> tuple[float, float, float, bool]:
    """(x, y, phi, converged): where the payload rests under robots gripped at robots_xy (N x 2, slope frame).

    At rest eq. 4's viscous friction vanishes, so the N tethers (eq. 2 springs from the robots to the rim nodes
    A(phi) p_i), gravity along the surface (`pull`, on the payload's mass) and the torsion k_r phi balance; the
    contact carries the rest along the normal. Damped Newton from `guess` (continuation: the previous point of
    a path), steps at most 0.1 m and 0.1 rad and shifted to a descent direction where the Hessian is not
    positive, so it follows the stable equilibrium it starts by. Where `pull` knows the relief, each tether's
    length is 3-D (its robot on the ground, its node at the ground's height under the payload's centre, as the
    plant's bodies rest): a robot a metre above or below the payload pulls harder than its xy distance says.
    Otherwise tethers are taken in the slope frame's xy.
    """
    x, y, phi = (float(v) for v in guess)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(phi)):  # Newton from NaN stays NaN
        raise ValueError(f"guess = {[x, y, phi]!r}: must be finite")
    nodes = [(float(a), float(b)) for a, b in np.asarray(nodes_body, dtype=float)]
    robots = [(float(a), float(b)) for a, b in np.asarray(robots_xy, dtype=float)[:, :2]]
    k, rest, kr, mass = (constants.tether_stiffness, constants.tether_rest_length, constants.torsion_stiffness,
                         constants.payload_mass)
    grounds = [pull.height(rx, ry) for rx, ry in robots] if pull.has_heights else None
    for _ in range(iterations):
        rises = None if grounds is None else [pull.height(x, y) - ground for ground in grounds]
        (gx, gy, gp), (hxx, hxy, hyy, hxp, hyp, hpp) = _tether_terms(robots, nodes, x, y, phi, k, rest, rises)
        ax, ay, axx, axy, ayx, ayy = pull.at(x, y)
        gx, gy, gp = gx - mass * ax, gy - mass * ay, gp + kr * phi
        hxx, hyy, hpp = hxx - mass * axx, hyy - mass * ayy, hpp + kr
        hxy = hxy - 0.5 * mass * (axy + ayx)
        step = _newton_step((hxx, hxy, hyy, hxp, hyp, hpp), (gx, gy, gp))
        scale = min(1.0, 0.1 / max(math.hypot(step[0], step[1]), 1e-300), 0.1 / max(abs(step[2]), 1e-300))
        x, y, phi = x + scale * step[0], y + scale * step[1], phi + scale * step[2]
        if scale == 1.0 and math.hypot(step[0], step[1]) < tolerance_m and abs(step[2]) < tolerance_m:
            return x, y, phi, True
    return x, y, phi, False


def tether_pulls(robots_xy, nodes_body: np.ndarray, constants: PhysicalConstants,
                 payload: tuple[float, float, float], pull: SurfacePull | None = None) -> np.ndarray:
    """(N x 2): each tether's pull on its robot (eq. 2 without damping, towards its node; zero when slack).
    With a `pull` that knows the relief, (N x 3): in 3-D, robots on the ground, nodes at the ground's height under
    the payload's centre (as `payload_equilibrium` takes them)."""
    x, y, phi = payload
    rotation = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    ends = np.array([x, y]) + np.asarray(nodes_body, dtype=float) @ rotation.T
    lines = ends - np.asarray(robots_xy, dtype=float)[:, :2]
    if pull is not None and pull.has_heights:
        rises = [pull.height(x, y) - pull.height(float(rx), float(ry)) for rx, ry in np.asarray(robots_xy)[:, :2]]
        lines = np.column_stack([lines, rises])
    lengths = np.linalg.norm(lines, axis=1)
    stretch = np.clip(lengths - constants.tether_rest_length, 0.0, None)
    return (constants.tether_stiffness * stretch / np.maximum(lengths, 1e-12))[:, None] * lines


def rotated_nodes(attach_angles_deg, radius: float, heading_rad: float) -> np.ndarray:
    """p_i turned by the payload's orientation phi (A(phi) p_i), N x 2."""
    nodes = node_positions_body(attach_angles_deg, radius)
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return nodes @ np.array([[c, -s], [s, c]]).T


def equilibrium_formation(payload_xy, attach_angles_deg, radius: float, constants: PhysicalConstants,
                          pull: SurfacePull) -> tuple[np.ndarray, float]:
    """(robots N x 2, heading phi rad): where the team grips so the payload rests at payload_xy on a surface.

    The formation is turned so its tethers face the local pull (the mean attach angle against gravity along
    the surface: heading 0 on the paper's plane, exactly `formation_slots` there), each robot radially out
    from its node with the least-norm stretches, then shifted until the equilibrium (torsion and the pull's
    change included) sits at payload_xy, to a micrometre.
    """
    x, y = (float(v) for v in np.asarray(payload_xy, dtype=float)[:2])
    angles = np.radians(np.asarray(attach_angles_deg, dtype=float))
    ax, ay = pull.at(x, y)[:2]
    heading = math.atan2(-ay, -ax) - math.atan2(float(np.sin(angles).sum()), float(np.cos(angles).sum()))
    heading = math.remainder(heading, math.tau)
    if abs(heading) < 1e-12:
        heading = 0.0  # the plane's formation to the bit, not turned by the rounding of a mean angle
    body = node_positions_body(attach_angles_deg, radius)
    robots = formation_slots(np.array([x, y]), rotated_nodes(attach_angles_deg, radius, heading), constants,
                             pull=np.array([ax, ay]))
    def miss(team: np.ndarray) -> np.ndarray:
        ex, ey, _, _ = payload_equilibrium(team, body, constants, pull, (x, y, heading))
        return np.array([x - ex, y - ey])

    return translate_team(robots, miss, 1e-6).robots, heading


@dataclass(frozen=True)
class TeamTranslation:
    """What `translate_team` found: the team where it stopped, whether its miss got under the tolerance, and
    the team of the smallest miss seen (with that miss)."""

    robots: np.ndarray
    converged: bool
    best: np.ndarray
    best_miss: np.ndarray


def translate_team(robots: np.ndarray, miss: Callable[[np.ndarray], np.ndarray], tolerance_m: float,
                   iterations: int = 20) -> TeamTranslation:
    """Newton on the team's translation (the N x 2 robots shifted together) until `miss(team)`, the 2-vector
    from where the payload rests to where it should, is under `tolerance_m`: finite differences of 0.1 mm,
    steps of at most 0.3 m (where the pull turns fast, shifting by the miss alone overshoots)."""
    best, best_miss = robots, None
    for _ in range(iterations):
        here = miss(robots)
        if best_miss is None or math.hypot(*here) < math.hypot(*best_miss):
            best, best_miss = robots, here
        if math.hypot(*here) < tolerance_m:
            return TeamTranslation(robots, True, best, best_miss)
        delta = 1e-4
        jacobian = np.column_stack([(here - miss(robots + step)) / delta for step in ((delta, 0.0), (0.0, delta))])
        try:
            shift = np.linalg.solve(jacobian, here)
        except np.linalg.LinAlgError:
            shift = here
        robots = robots + shift * min(1.0, 0.3 / max(float(np.hypot(*shift)), 1e-300))
    return TeamTranslation(robots, False, best, best_miss)
