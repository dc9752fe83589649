"""Where a spine can hold: eq. 5 of the paper applied to the traced surface.

Angle convention (all angles here): psi is the inclination of the surface traced by the tip
centre to the surface's mean plane, measured in the loading direction (+x, the last array axis):
psi > 0 where the traced surface rises along the pull, i.e. on a face the spine is pulled into.
psi_load is the angle of the pull on the spine to the mean plane, positive when the pull lifts the
spine away from the surface. The contact force lies in a friction cone of half-angle arctan(mu)
about the traced-surface normal, so the spine holds where psi >= psi_min (eq. 5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_hil.grip.surface import normal_angle, traced_surface


def minimum_grip_angle(load_angle_rad: float, friction: float) -> float:
    """psi_min = psi_load + arccot(mu) (eq. 5), radians; `friction` is mu, the spine-rock coefficient.

    arccot(mu) = atan2(1, mu): 90 deg for a frictionless tip, 45 deg at mu = 1.
    """
    if friction < 0:
        raise ValueError(f"friction {friction!r}: must be >= 0")
    return float(load_angle_rad + np.arctan2(1.0, friction))


@dataclass(frozen=True)
class TipEngagement:
    """One tip radius on one surface: the traced surface, psi at every point, and the grip points."""

    tip_radius_um: float     # r_s
    traced_um: np.ndarray    # height of the tip centre over each grid point
    psi_rad: np.ndarray      # psi, see the module docstring
    psi_min_rad: float       # psi_min of eq. 5
    grippable: np.ndarray    # bool: psi >= psi_min

    @property
    def grippable_fraction(self) -> float:
        return float(self.grippable.mean())


def engage(heights_um: np.ndarray, spacing_um: float, tip_radius_um: float, *, friction: float,
           load_angle_deg: float) -> TipEngagement:
    """The grip points of a tip of radius r_s = `tip_radius_um` on a profile or height field."""
    traced = traced_surface(heights_um, spacing_um, tip_radius_um)
    psi = normal_angle(traced, spacing_um)
    psi_min = minimum_grip_angle(np.radians(load_angle_deg), friction)
    return TipEngagement(tip_radius_um, traced, psi, psi_min, psi >= psi_min)
