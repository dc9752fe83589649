"""Static equilibrium of the team: where robots must grip so the payload rests where we want.

With the payload at rest, viscous friction (eq. 4) vanishes, so the tethers alone hold the
payload against the slope: sum_i k_t e_i u_i = -M f_g (tangential part), e_i the stretch of
tether i and u_i its direction. The formation puts every robot radially outward from its node,
which makes the tethers' torques vanish, and picks the least-norm non-negative stretches.
"""

from __future__ import annotations

import numpy as np

from craterhaul.model import PhysicalConstants


def node_positions_body(attach_angles_deg: list[float] | np.ndarray, radius: float) -> np.ndarray:
    """p_i: the tether nodes on the payload rim in the body frame, (N x 2)."""
    angles = np.radians(np.asarray(attach_angles_deg, dtype=float))
    return radius * np.column_stack([np.cos(angles), np.sin(angles)])


def rest_penetration(mass: float, constants: PhysicalConstants) -> float:
    """delta at rest under the normal weight: k_c delta^1.5 = m g cos(theta)."""
    normal_weight = mass * constants.gravity * np.cos(constants.slope)
    return float((normal_weight / constants.contact_stiffness) ** (2.0 / 3.0))


def equilibrium_stretches(nodes: np.ndarray, constants: PhysicalConstants, active: np.ndarray | None = None
                          ) -> np.ndarray:
    """Least-norm non-negative tether stretches e_i that hold the payload still on the slope."""
    directions = nodes / np.linalg.norm(nodes, axis=1, keepdims=True)
    if active is not None:
        directions = directions * np.asarray(active, dtype=float)[:, None]
    load = -constants.payload_mass * constants.gravity_vector[:2] / constants.tether_stiffness
    regularisation = 1e-6
    matrix = np.vstack([directions.T, np.sqrt(regularisation) * np.eye(len(nodes))])
    target = np.concatenate([load, np.zeros(len(nodes))])
    from scipy.optimize import lsq_linear  # here, not at the top: scipy.optimize costs 0.3 s to import

    return lsq_linear(matrix, target, bounds=(0.0, np.inf)).x


def formation_slots(payload_xy: np.ndarray, nodes: np.ndarray, constants: PhysicalConstants,
                    stretches: np.ndarray | None = None) -> np.ndarray:
    """Where each robot grips (N x 2) so that a payload at `payload_xy` (phi = 0) is in equilibrium."""
    if stretches is None:
        stretches = equilibrium_stretches(nodes, constants)
    directions = nodes / np.linalg.norm(nodes, axis=1, keepdims=True)
    reach = constants.tether_rest_length + stretches
    return np.asarray(payload_xy, dtype=float)[:2] + nodes + reach[:, None] * directions


def initial_robot_positions(profile) -> np.ndarray:
    """Where every robot starts (N x 3): gripped at its slot around the payload's start, resting on the plane.

    The plant places the robots here and each robot's flight software starts its estimate here.
    """
    constants = PhysicalConstants.from_profile(profile)
    nodes = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m)
    slots = formation_slots(np.asarray(profile.payload.start)[:2], nodes, constants)
    height = -rest_penetration(constants.robot_mass, constants)
    return np.column_stack([slots, np.full(len(nodes), height)])
