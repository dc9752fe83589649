"""Rock materials for the spine capacity of eq. 6, with a fitted effective strength.

Real rock tensile strengths (a few MPa to ~15 MPa) put into eq. 6 give micronewtons per spine,
while microspines on rock hold 1-2 N each: the strength in eq. 6 acts as an effective, fitted
sigma_max. The calibration is one factor common to every rock: sigma_max = K * tensile strength,
with K chosen so that a basalt contact of effective radius R = 20 um (an r_s = 25 um tip on an
r_a = 100 um asperity, eq. 7) bears 1 N in the Hertz form of eq. 6. Rocks then keep their order
and ratios (weaker, softer rock holds less) while the absolute level matches measured spines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Steel spine tip, for the contact modulus E* of the spine-rock pair.
SPINE_YOUNGS_MODULUS_PA = 200e9
SPINE_POISSON_RATIO = 0.30

CALIBRATION_RADIUS_M = 20e-6    # R of eq. 7 for r_s = 25 um on r_a = 100 um
CALIBRATION_FORCE_N = 1.0
CALIBRATION_ROCK = "basalt"

# f_max = coefficient * (pi sigma_max / (1 - 2 nu))^3 * R^2 / E*^2
FORM_COEFFICIENTS = {"paper": 0.5, "hertz": 4.5}


@dataclass(frozen=True)
class Material:
    """A rock: E (Young's modulus), nu (Poisson's ratio, the paper's mu in eq. 6), tensile strength."""

    name: str
    youngs_modulus_pa: float     # E
    poisson_ratio: float         # nu
    tensile_strength_pa: float   # measured tensile strength (not sigma_max)

    @property
    def contact_modulus_pa(self) -> float:
        """E*: 1/E* = (1 - nu^2)/E + (1 - nu_spine^2)/E_spine (steel tip on rock)."""
        return 1.0 / ((1 - self.poisson_ratio ** 2) / self.youngs_modulus_pa
                      + (1 - SPINE_POISSON_RATIO ** 2) / SPINE_YOUNGS_MODULUS_PA)

    @property
    def effective_strength_pa(self) -> float:
        """sigma_max of eq. 6: the tensile strength times the common calibration factor K."""
        return self.tensile_strength_pa * STRENGTH_CALIBRATION_FACTOR


def strength_for_force(force_n: float, radius_m: float, material: Material, form: str = "hertz") -> float:
    """The sigma_max (Pa) for which eq. 6 gives `force_n` at effective radius R = `radius_m`."""
    coefficient = FORM_COEFFICIENTS[form]
    cube = force_n * material.contact_modulus_pa ** 2 / (coefficient * radius_m ** 2)
    return cube ** (1.0 / 3.0) * (1 - 2 * material.poisson_ratio) / math.pi


# Typical laboratory values (order of magnitude; the calibration absorbs the absolute level).
MATERIALS: dict[str, Material] = {m.name: m for m in (
    Material("basalt", 60e9, 0.25, 14e6),
    Material("granite", 50e9, 0.25, 10e6),
    Material("anorthosite", 80e9, 0.29, 12e6),
    Material("sandstone", 15e9, 0.20, 4e6),
    Material("regolith_breccia", 12e9, 0.25, 3e6),
)}

STRENGTH_CALIBRATION_FACTOR = (strength_for_force(CALIBRATION_FORCE_N, CALIBRATION_RADIUS_M,
                                                  MATERIALS[CALIBRATION_ROCK], "hertz")
                               / MATERIALS[CALIBRATION_ROCK].tensile_strength_pa)


def material_named(name: str) -> Material:
    """The material called `name`; ValueError naming the choices otherwise."""
    try:
        return MATERIALS[name]
    except KeyError:
        raise ValueError(f"unknown material {name!r} (choose from {', '.join(MATERIALS)})") from None
