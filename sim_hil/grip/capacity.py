"""How much load spines bear on a rough surface: eq. 6 and 7 per spine, f_load per robot.

A robot's spines land at random places. A spine that lands on a point it cannot hold drags along
the loading direction (+x) — the paper's flexure lets each spine stretch and slide relative to its
neighbours — and catches the first grip point it meets within `drag_um`; if it meets none, it
contributes 0. f_load is the sum of f_max over the s spines (paper section V). The distribution of
f_load over landings is precomputed once per surface; `GripCapacityModel.draw` then costs one
vector of s random indices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sim_hil.grip import _checks
from sim_hil.grip.engagement import TipEngagement, engage, minimum_grip_angle
from sim_hil.grip.materials import FORM_COEFFICIENTS, Material, material_named
from sim_hil.grip.surface import curvature_along_load, height_field

if TYPE_CHECKING:
    from craterhaul.profile import SurfaceSection

# Asperities flatter than this (um) count as this flat: R of eq. 7 is then r_s to 1e-4.
FLAT_ASPERITY_RADIUS_UM = 1.0e6


def _radii(name: str, radius_um: np.ndarray | float, infinite_ok: bool = False) -> np.ndarray:
    """`radius_um` as an array, every value > 0 (and finite unless `infinite_ok`), else ValueError."""
    radii = np.asarray(radius_um, dtype=np.float64)
    ok = (radii > 0) & (np.isfinite(radii) | (infinite_ok & (radii == np.inf)))
    if not ok.all():
        bad = float(radii[~ok].flat[0])
        raise ValueError(f"{name} {bad!r}: every radius must be a {'' if infinite_ok else 'finite '}number > 0")
    return radii


def _effective_radius_um(tip_radius_um: np.ndarray | float,
                         asperity_radius_um: np.ndarray | float) -> np.ndarray | float:
    return 1.0 / (1.0 / np.asarray(tip_radius_um) + 1.0 / np.asarray(asperity_radius_um))


def effective_radius_um(tip_radius_um: np.ndarray | float,
                        asperity_radius_um: np.ndarray | float) -> np.ndarray | float:
    """R of eq. 7: 1/R = 1/r_s + 1/r_a, with r_s the tip radius and r_a the asperity radius (um).

    r_s must be finite and > 0; r_a > 0, and may be inf (a flat asperity: R = r_s).
    """
    return _effective_radius_um(_radii("tip_radius_um", tip_radius_um),
                                _radii("asperity_radius_um", asperity_radius_um, infinite_ok=True))


def _spine_capacity_n(radius_um: np.ndarray | float, material: Material, form: str) -> np.ndarray | float:
    radius_m = np.asarray(radius_um) * 1e-6
    stress_term = math.pi * material.effective_strength_pa / (1.0 - 2.0 * material.poisson_ratio)
    return FORM_COEFFICIENTS[form] * stress_term ** 3 * radius_m ** 2 / material.contact_modulus_pa ** 2


def spine_capacity_n(effective_radius_um: np.ndarray | float, material: Material,
                     form: str = "hertz") -> np.ndarray | float:
    """f_max of eq. 6 (N): the load one spine bears before the asperity fails in tension.

    form="hertz" (what the plant uses): f_max = (9/2) (pi sigma_max / (1 - 2 nu))^3 R^2 / E*^2,
    from the Hertz contact's peak tensile stress (1 - 2 nu) p0 / 3 reaching sigma_max.
    form="paper": eq. 6 as printed, the same without the 9/2 (coefficient 1/2).
    sigma_max is the material's fitted effective strength, E* the steel-rock contact modulus,
    nu the rock's Poisson ratio (written mu in the paper). Scales as R^2 sigma_max^3 / E*^2.
    R (um) must be finite and > 0: a zero, negative or non-finite radius is a ValueError (R^2
    would otherwise turn a negative radius into a positive force).
    """
    _check_form(form)
    return _spine_capacity_n(_radii("effective_radius_um", effective_radius_um), material, form)


def _check_form(form: str) -> None:
    if form not in FORM_COEFFICIENTS:
        raise ValueError(f"form {form!r}: must be one of {', '.join(FORM_COEFFICIENTS)}")


def asperity_radius_um(heights_um: np.ndarray, spacing_um: float, engagement: TipEngagement) -> np.ndarray:
    """r_a at every grid point: the radius of curvature of the rock where the tip touches it.

    The contact point lies r_s from the tip centre against the traced surface's normal, i.e.
    r_s sin(psi) ahead along +x; there the rock's section along the load gives
    kappa = z'' / (1 + z'^2)^(3/2) and r_a = 1 / |kappa|. Concave contacts (a tip in a pit)
    are counted like convex ones of the same radius: conservative, it keeps R <= r_s.
    """
    kappa = np.abs(curvature_along_load(heights_um, spacing_um))
    shift = np.rint(engagement.tip_radius_um * np.sin(engagement.psi_rad) / spacing_um).astype(np.intp)
    columns = (np.arange(heights_um.shape[-1]) + shift) % heights_um.shape[-1]
    at_contact = np.take_along_axis(kappa, columns, axis=-1)
    return np.minimum(1.0 / np.maximum(at_contact, 1.0 / FLAT_ASPERITY_RADIUS_UM), FLAT_ASPERITY_RADIUS_UM)


def landing_capacity_n(heights_um: np.ndarray, spacing_um: float, engagement: TipEngagement,
                       material: Material, drag_um: float, form: str = "hertz") -> np.ndarray:
    """f_max of one spine that lands on each grid point and drags up to `drag_um` along +x (N).

    0 where no grip point lies within the drag. Same shape as the surface (rows wrap around).
    """
    _checks.positive("spacing_um", spacing_um)
    _checks.non_negative("drag_um", drag_um)
    _check_form(form)
    # r_s > 0 (engage checked it) and 1 <= r_a <= 1e6 by construction: R needs no check here.
    f_max = np.where(engagement.grippable,
                     _spine_capacity_n(_effective_radius_um(engagement.tip_radius_um,
                                                            asperity_radius_um(heights_um, spacing_um,
                                                                               engagement)),
                                       material, form), 0.0)
    rows = np.atleast_2d(f_max)
    grippable = np.atleast_2d(engagement.grippable)
    nx = rows.shape[-1]
    # Index of the next grip point at or after each column, found by a reverse running minimum
    # over two copies of each row (the patch is periodic).
    column = np.arange(2 * nx)
    candidates = np.where(np.concatenate([grippable, grippable], axis=-1), column, 4 * nx)
    next_grip = np.minimum.accumulate(candidates[:, ::-1], axis=-1)[:, ::-1][:, :nx]
    steps = drag_um / spacing_um  # may overflow to inf for a huge drag on a fine grid
    reach = nx - 1 if steps >= nx - 1 else int(steps)
    caught = next_grip - column[:nx] <= reach
    values = np.take_along_axis(rows, np.where(caught, next_grip, 0) % nx, axis=-1)
    return np.where(caught, values, 0.0).reshape(f_max.shape)


def default_spacing_um(correlation_length_um: float, tip_radii_um: list[float] | tuple[float, ...]) -> float:
    """Grid step resolving the smallest tip (4 steps per r_s) and the roughness (8 per correlation length)."""
    _checks.positive("correlation_length_um", correlation_length_um)
    for radius in tip_radii_um:
        _checks.positive("tip_radius_um", radius)
    return min(min(tip_radii_um) / 4.0, correlation_length_um / 8.0)


def default_grid_points(correlation_length_um: float, spacing_um: float, drag_um: float,
                        largest: int = 1024) -> int:
    """Patch size (points per side, a power of two <= `largest`): >= 20 correlation lengths and 2 drags."""
    _checks.positive("correlation_length_um", correlation_length_um)
    _checks.positive("spacing_um", spacing_um)
    _checks.non_negative("drag_um", drag_um)
    wanted = max(20.0 * correlation_length_um, 2.0 * drag_um) / spacing_um
    if not wanted < largest:  # also a quotient that overflowed to inf
        return int(largest)
    return int(min(largest, max(64, 2 ** math.ceil(math.log2(wanted)))))


def _check_model_arguments(tip_radius_um: float, spines: int, friction: float, load_angle_deg: float,
                           drag_um: float, form: str, hold_threshold_n: float) -> None:
    """The checks `from_heights` and `from_surface` share, made before any surface work."""
    _checks.positive("tip_radius_um", tip_radius_um)
    _checks.count("spines", spines)
    _checks.non_negative("friction", friction)
    _checks.load_angle("load_angle_deg", load_angle_deg)
    _checks.non_negative("drag_um", drag_um)
    _check_form(form)
    _checks.non_negative("hold_threshold_n", hold_threshold_n)


@dataclass(frozen=True)
class GripCapacityModel:
    """The distribution of one robot's grip capacity f_load on a surface; `draw` samples it.

    Build with `from_surface` (or `from_section` for a profile's [surface]). A draw below
    `hold_threshold_n` returns 0.0: that grip attempt fails.
    """

    spines: int                     # s
    landing_capacity_n: np.ndarray  # one spine's f_max after its drag, per landing point (flat)
    hold_threshold_n: float
    grippable_fraction: float       # fraction of grid points with psi >= psi_min
    parameters: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _checks.count("spines", self.spines)
        _checks.non_negative("hold_threshold_n", self.hold_threshold_n)

    @classmethod
    def from_heights(cls, heights_um: np.ndarray, spacing_um: float, material: str | Material,
                     tip_radius_um: float, spines: int, *, friction: float = 0.3,
                     load_angle_deg: float = 0.0, drag_um: float = 1000.0, form: str = "hertz",
                     hold_threshold_n: float = 1.0,
                     engagement: TipEngagement | None = None) -> GripCapacityModel:
        """The model on a given height field (um, loading direction along +x, the last axis).

        `engagement`, if given, must be `engage(heights_um, ...)` with the same tip, friction and
        load angle: it saves recomputing the traced surface.

        Every argument is checked here, once (ValueError naming it): finite heights, tip radius
        and spacing > 0, an integer `spines` >= 1 (2.5 is refused, not truncated), friction and
        drag finite and >= 0, -90 < `load_angle_deg` < 90 (see `engage` for why a steep pull
        legitimately gives zero capacity inside that range).
        """
        _check_model_arguments(tip_radius_um, spines, friction, load_angle_deg, drag_um, form,
                               hold_threshold_n)
        _checks.positive("spacing_um", spacing_um)
        heights_um = np.asarray(heights_um, dtype=np.float64)
        _checks.finite_heights("heights_um", heights_um)
        rock = material if isinstance(material, Material) else material_named(material)
        if engagement is None:
            engagement = engage(heights_um, spacing_um, tip_radius_um, friction=friction,
                                load_angle_deg=load_angle_deg)
        elif engagement.tip_radius_um != tip_radius_um:
            raise ValueError(f"engagement was computed for tip_radius_um {engagement.tip_radius_um!r}, "
                             f"not {tip_radius_um!r}")
        elif engagement.grippable.shape != heights_um.shape:
            raise ValueError(f"engagement was computed on a {engagement.grippable.shape} surface, "
                             f"not heights_um {heights_um.shape}")
        elif engagement.psi_min_rad != minimum_grip_angle(math.radians(load_angle_deg), friction):
            raise ValueError("engagement was computed for another friction or load_angle_deg")
        per_landing = landing_capacity_n(heights_um, spacing_um, engagement, rock, drag_um, form)
        per_landing = per_landing.ravel()
        per_landing.setflags(write=False)
        parameters = {"material": rock.name, "tip_radius_um": tip_radius_um, "friction": friction,
                      "load_angle_deg": load_angle_deg, "drag_um": drag_um, "form": form,
                      "spacing_um": spacing_um, "grid": list(np.shape(heights_um))}
        return cls(int(spines), per_landing, float(hold_threshold_n), engagement.grippable_fraction,
                   parameters)

    @classmethod
    def from_surface(cls, rms_um: float, correlation_length_um: float, material: str | Material,
                     tip_radius_um: float, spines: int, seed: int, *, friction: float = 0.3,
                     load_angle_deg: float = 0.0, drag_um: float = 1000.0, form: str = "hertz",
                     hold_threshold_n: float = 1.0, spacing_um: float | None = None,
                     grid_points: int | None = None) -> GripCapacityModel:
        """The model on a fresh random surface of RMS roughness `rms_um` drawn from `seed`.

        All arguments are checked before the surface is drawn (see `from_heights`); `rms_um`,
        `correlation_length_um` and a given `spacing_um` must be finite and > 0, `seed` an
        integer >= 0, a given `grid_points` an integer >= 2.
        """
        _checks.positive("rms_um", rms_um)
        _checks.positive("correlation_length_um", correlation_length_um)
        _check_model_arguments(tip_radius_um, spines, friction, load_angle_deg, drag_um, form,
                               hold_threshold_n)
        _checks.count("seed", seed, least=0)
        if spacing_um is not None:
            _checks.positive("spacing_um", spacing_um)
        if grid_points is not None:
            _checks.count("grid_points", grid_points, least=2)
        if not isinstance(material, Material):
            material_named(material)
        spacing = spacing_um if spacing_um is not None else default_spacing_um(correlation_length_um,
                                                                               [tip_radius_um])
        points = grid_points if grid_points is not None else default_grid_points(correlation_length_um,
                                                                                 spacing, drag_um)
        heights = height_field(rms_um, correlation_length_um, (points, points), spacing, seed)
        model = cls.from_heights(heights, spacing, material, tip_radius_um, spines, friction=friction,
                                 load_angle_deg=load_angle_deg, drag_um=drag_um, form=form,
                                 hold_threshold_n=hold_threshold_n)
        model.parameters.update(rms_um=rms_um, correlation_length_um=correlation_length_um, seed=seed)
        return model

    @classmethod
    def from_section(cls, section: SurfaceSection, seed: int) -> GripCapacityModel:
        """The model for a profile's [surface]; `seed` is the run's seed (mission.seed + surface.seed)."""
        from craterhaul.profile import ProfileError  # the sim side must not need the CLI package

        try:
            material_named(section.material)
        except ValueError as error:
            raise ProfileError(f"surface.material = {section.material!r}: {error}") from None
        return cls.from_surface(section.rms_um, section.correlation_length_um, section.material,
                                section.tip_radius_um, section.spines, seed,
                                friction=section.friction, load_angle_deg=section.load_angle_deg,
                                drag_um=section.drag_um, form=section.form,
                                hold_threshold_n=section.hold_threshold_n)

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """`count` independent grip attempts' f_load (N), failed ones as 0.0."""
        landings = rng.integers(0, self.landing_capacity_n.size, size=(count, self.spines))
        totals = self.landing_capacity_n[landings].sum(axis=1)
        return np.where(totals >= self.hold_threshold_n, totals, 0.0)

    def draw(self, rng: np.random.Generator) -> float:
        """One grip attempt's capacity f_load (N); 0.0 means the grip failed."""
        landings = rng.integers(0, self.landing_capacity_n.size, size=self.spines)
        total = float(self.landing_capacity_n[landings].sum())
        return total if total >= self.hold_threshold_n else 0.0

    @property
    def catch_fraction(self) -> float:
        """Probability that one spine catches a grip point within its drag."""
        return float(np.count_nonzero(self.landing_capacity_n) / self.landing_capacity_n.size)

    def percentiles(self, quantiles: tuple[float, ...] = (5, 50, 95), landings: int = 1000,
                    seed: int = 0) -> dict[str, float]:
        """f_load percentiles (N) over `landings` seeded grip attempts, as {"p5": ..., ...}."""
        values = self.sample(landings, np.random.default_rng(seed))
        return {f"p{q:g}": float(np.percentile(values, q)) for q in quantiles}

    def failure_probability(self, landings: int = 1000, seed: int = 0) -> float:
        """Fraction of seeded grip attempts that fail (capacity below the hold threshold)."""
        return float(np.mean(self.sample(landings, np.random.default_rng(seed)) == 0.0))
