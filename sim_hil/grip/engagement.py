"""Where a spine can hold: eq. 5 of the paper applied to the traced surface.

Angle convention (all angles here): psi is the inclination of the surface traced by the tip
centre to the surface's mean plane, measured in the loading direction (+x, the last array axis):
psi > 0 where the traced surface rises along the pull, i.e. on a face the spine is pulled into.
psi_load is the angle of the pull on the spine to the mean plane, positive when the pull lifts the
spine away from the surface. The contact force lies in a friction cone of half-angle arctan(mu)
about the traced-surface normal, so the spine holds where psi >= psi_min (eq. 5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_hil.grip import _checks
from sim_hil.grip.surface import normal_angle, traced_surface


def minimum_grip_angle(load_angle_rad: float, friction: float) -> float:
    """psi_min = psi_load + arccot(mu) (eq. 5), radians; `friction` is mu, the spine-rock coefficient.

    arccot(mu) = atan2(1, mu): 90 deg for a frictionless tip, 45 deg at mu = 1.
    `load_angle_rad` must lie strictly between -pi/2 and pi/2 (see `engage`).
    """
    _checks.non_negative("friction", friction)
    if not -math.pi / 2 < load_angle_rad < math.pi / 2:
        raise ValueError(f"load_angle_rad {load_angle_rad!r}: must be > -pi/2 and < pi/2")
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
    """The grip points of a tip of radius r_s = `tip_radius_um` on a profile or height field.

    `load_angle_deg` is psi_load of eq. 5 and must lie strictly between -90 and 90: it is the
    angle to the mean plane of a pull *along* the loading direction (+x), so |psi_load| >= 90
    would be a pull with no component along the load, outside the model; it is refused.
    Inside that range no point holds once psi_load >= arctan(mu) (16.7 deg at mu = 0.3): psi of
    a traced surface stays below 90 deg, so psi >= psi_min = psi_load + arccot(mu) cannot hold.
    That empty grip set (every capacity 0) is the model's answer, not an error: a pull that
    lifts the spine off the rock more steeply than the friction cone allows holds nowhere.
    """
    heights_um = np.asarray(heights_um, dtype=np.float64)
    _checks.finite_heights("heights_um", heights_um)
    _checks.positive("spacing_um", spacing_um)
    _checks.positive("tip_radius_um", tip_radius_um)
    _checks.non_negative("friction", friction)
    _checks.load_angle("load_angle_deg", load_angle_deg)
    traced = traced_surface(heights_um, spacing_um, tip_radius_um)
    psi = normal_angle(traced, spacing_um)
    psi_min = minimum_grip_angle(np.radians(load_angle_deg), friction)
    return TipEngagement(tip_radius_um, traced, psi, psi_min, psi >= psi_min)
