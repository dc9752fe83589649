"""The microspine grip model (issue 3): surfaces, traced surface, eq. 5, eq. 6/7, f_load, CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from craterhaul.app.cli import main
from craterhaul.profile import ProfileError, SurfaceSection
from sim_hil.grip.capacity import (
    GripCapacityModel,
    asperity_radius_um,
    effective_radius_um,
    spine_capacity_n,
)
from sim_hil.grip.engagement import TipEngagement, engage, minimum_grip_angle
from sim_hil.grip.materials import (
    CALIBRATION_RADIUS_M,
    MATERIALS,
    STRENGTH_CALIBRATION_FACTOR,
    Material,
)
from sim_hil.grip.surface import (
    height_field,
    normal_angle,
    sample_autocorrelation,
    surface_profile,
    traced_surface,
)

# --- surfaces ------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_height_field_has_the_requested_rms_and_gaussian_autocorrelation(seed: int) -> None:
    # 512 samples a side, correlation length 7 samples: L / correlation length = 73.
    z = height_field(80.0, 7.0, (512, 512), 1.0, seed)
    assert abs(z.std() / 80.0 - 1.0) < 0.05
    assert abs(sample_autocorrelation(z, 7) - math.exp(-1.0)) < 0.05
    assert abs(z.mean()) < 1e-9  # heights are from the mean plane


def test_profile_has_the_requested_rms_and_autocorrelation() -> None:
    z = surface_profile(50.0, 8.0, 2 ** 16, 1.0, seed=4)
    assert abs(z.std() / 50.0 - 1.0) < 0.05
    assert abs(sample_autocorrelation(z, 8) - math.exp(-1.0)) < 0.05


def test_surfaces_come_from_their_seed() -> None:
    a = height_field(10.0, 5.0, (32, 32), 1.0, seed=7)
    assert np.array_equal(a, height_field(10.0, 5.0, (32, 32), 1.0, seed=7))
    assert not np.allclose(a, height_field(10.0, 5.0, (32, 32), 1.0, seed=8))


# --- traced surface and psi ------------------------------------------------------------------


def _brute_force_traced(z: np.ndarray, spacing: float, radius: float) -> np.ndarray:
    """max over grid offsets |u| <= r of z(x + u) + sqrt(r^2 - |u|^2), wrapping, point by point."""
    out = np.empty_like(z)
    for index in np.ndindex(z.shape):
        best = -np.inf
        for other in np.ndindex(z.shape):
            offset = [(o - i + n // 2) % n - n // 2 for o, i, n in zip(other, index, z.shape, strict=True)]
            distance2 = sum((d * spacing) ** 2 for d in offset)
            if distance2 <= radius ** 2:
                best = max(best, z[other] + math.sqrt(radius ** 2 - distance2))
        out[index] = best
    return out


def test_traced_profile_agrees_with_brute_force() -> None:
    z = surface_profile(20.0, 6.0, 64, 2.0, seed=3)
    assert np.allclose(traced_surface(z, 2.0, 11.0), _brute_force_traced(z, 2.0, 11.0), atol=1e-9)


def test_traced_height_field_agrees_with_brute_force() -> None:
    z = height_field(20.0, 6.0, (20, 24), 2.0, seed=5)
    assert np.allclose(traced_surface(z, 2.0, 9.0), _brute_force_traced(z, 2.0, 9.0), atol=1e-3)


def test_traced_surface_of_a_spike_is_a_sphere_and_psi_follows_the_rise() -> None:
    # A needle under a tip: the tip centre rides a circle of radius r_s around the needle top.
    spacing, radius = 1.0, 30.0
    z = np.full(201, -1000.0)
    z[100] = 0.0
    traced = traced_surface(z, spacing, radius)
    x = (np.arange(201) - 100) * spacing
    inside = np.abs(x) <= 20
    assert np.allclose(traced[inside], np.sqrt(radius ** 2 - x[inside] ** 2))
    psi = normal_angle(traced, spacing)
    # Before the needle the traced surface rises along +x (psi > 0): the face the spine is pulled into.
    assert psi[85] > 0 > psi[115]
    assert psi[85] == pytest.approx(math.asin(15 / radius), abs=0.01)


# --- eq. 5 -----------------------------------------------------------------------------------


@pytest.mark.parametrize("load_deg", [-20.0, 0.0, 15.0])
def test_psi_min_limits(load_deg: float) -> None:
    load = math.radians(load_deg)
    assert math.degrees(minimum_grip_angle(load, 1e-9)) == pytest.approx(load_deg + 90.0, abs=1e-6)
    assert math.degrees(minimum_grip_angle(load, 1.0)) == pytest.approx(load_deg + 45.0)
    # More friction, shallower faces hold.
    assert minimum_grip_angle(load, 0.6) < minimum_grip_angle(load, 0.3)


def test_smaller_tip_finds_at_least_as_many_grip_points() -> None:
    # A surface rough at the scale of the tips (correlation length 50 um): small tips reach into
    # pits that large tips bridge.
    for seed in (1, 2):
        z = height_field(100.0, 50.0, (192, 192), 2.5, seed)
        fractions = [engage(z, 2.5, r, friction=0.3, load_angle_deg=0.0).grippable_fraction
                     for r in (10.0, 50.0, 100.0)]
        assert fractions[0] > 0
        assert fractions[0] >= fractions[1] >= fractions[2]


# --- eq. 6 and 7 -----------------------------------------------------------------------------


def test_f_max_scales_as_r_squared_strength_cubed_and_inverse_modulus_squared() -> None:
    rock = MATERIALS["granite"]
    f = spine_capacity_n(10.0, rock)
    assert spine_capacity_n(30.0, rock) / f == pytest.approx(9.0)
    stronger = Material("test", rock.youngs_modulus_pa, rock.poisson_ratio, 2 * rock.tensile_strength_pa)
    assert spine_capacity_n(10.0, stronger) / f == pytest.approx(8.0)
    softer = Material("soft", rock.youngs_modulus_pa / 3, rock.poisson_ratio, rock.tensile_strength_pa)
    ratio = (rock.contact_modulus_pa / softer.contact_modulus_pa) ** 2
    assert spine_capacity_n(10.0, softer) / f == pytest.approx(ratio)
    assert ratio > 4  # the rock dominates E*: a third of E gives several times the force
    assert spine_capacity_n(10.0, rock, "hertz") / spine_capacity_n(10.0, rock, "paper") == pytest.approx(9.0)


def test_eq7_and_the_calibration() -> None:
    assert effective_radius_um(25.0, 100.0) == pytest.approx(20.0)
    assert effective_radius_um(25.0, 1e12) == pytest.approx(25.0)
    # The calibration point: basalt, R = 20 um, Hertz form, 1 N; real strength times K ~ 100.
    assert spine_capacity_n(CALIBRATION_RADIUS_M * 1e6, MATERIALS["basalt"]) == pytest.approx(1.0)
    assert 30 < STRENGTH_CALIBRATION_FACTOR < 1000
    # Weaker, softer lunar breccia holds less than basalt.
    assert spine_capacity_n(20.0, MATERIALS["regolith_breccia"]) < 0.5


def test_asperity_radius_is_the_curvature_radius_at_a_peak() -> None:
    spacing, amplitude, wavelength = 1.0, 40.0, 400.0
    x = np.arange(400) * spacing
    z = amplitude * np.cos(2 * np.pi * x / wavelength)
    engagement = TipEngagement(5.0, z + 5.0, np.zeros_like(z), 1.0, np.zeros(z.shape, bool))
    r_a = asperity_radius_um(z, spacing, engagement)
    assert r_a[0] == pytest.approx(1.0 / (amplitude * (2 * np.pi / wavelength) ** 2), rel=1e-3)


# --- f_load ----------------------------------------------------------------------------------


def test_typical_spine_bears_about_one_newton() -> None:
    model = GripCapacityModel.from_surface(100.0, 100.0, "basalt", 25.0, 40, seed=3)
    caught = model.landing_capacity_n[model.landing_capacity_n > 0]
    assert 0.5 < np.median(caught) < 2.5


def test_rougher_surface_holds_more_and_fails_less() -> None:
    smooth = GripCapacityModel.from_surface(50.0, 100.0, "basalt", 25.0, 20, seed=2, grid_points=256)
    rough = GripCapacityModel.from_surface(150.0, 100.0, "basalt", 25.0, 20, seed=2, grid_points=256)
    assert rough.percentiles()["p50"] > smooth.percentiles()["p50"]
    assert smooth.failure_probability() > rough.failure_probability()


def test_drag_lets_spines_reach_grip_points() -> None:
    kwargs = {"grid_points": 256, "seed": 5}
    stuck = GripCapacityModel.from_surface(100.0, 100.0, "basalt", 25.0, 10, drag_um=0.0, **kwargs)
    dragging = GripCapacityModel.from_surface(100.0, 100.0, "basalt", 25.0, 10, drag_um=500.0, **kwargs)
    # Without drag a spine holds only where it lands.
    assert stuck.catch_fraction == pytest.approx(stuck.grippable_fraction)
    assert dragging.catch_fraction > 3 * stuck.catch_fraction


def test_draw_is_seeded_cheap_and_honours_the_hold_threshold() -> None:
    model = GripCapacityModel.from_surface(100.0, 100.0, "basalt", 25.0, 40, seed=1, grid_points=256)
    a = [model.draw(np.random.default_rng(9)) for _ in range(3)]
    assert a[0] == a[1] == a[2] > 0
    rng = np.random.default_rng(1)
    draws = np.array([model.draw(rng) for _ in range(2000)])
    assert draws.std() > 0  # a distribution, not one number
    strict = GripCapacityModel(model.spines, model.landing_capacity_n, 1e6, model.grippable_fraction)
    assert strict.draw(np.random.default_rng(1)) == 0.0


def test_model_from_the_profile_surface_section() -> None:
    section = SurfaceSection(correlation_length_um=100.0, spines=12)
    model = GripCapacityModel.from_section(section, seed=1)
    assert model.spines == 12 and model.parameters["tip_radius_um"] == section.tip_radius_um
    with pytest.raises(ProfileError, match="surface.material"):
        GripCapacityModel.from_section(SurfaceSection(material="cheese"), seed=1)


# --- argument checks (QA sweep) ---------------------------------------------------------------

SURFACE = {"rms_um": 100.0, "correlation_length_um": 100.0, "material": "basalt", "tip_radius_um": 25.0,
           "spines": 10, "seed": 1}


@pytest.mark.parametrize("radius", [-20.0, 0.0, math.nan, math.inf, -math.inf])
def test_spine_capacity_refuses_a_radius_that_is_not_positive_and_finite(radius: float) -> None:
    # -20 used to give 1.0 N, the same as +20: the radius is squared.
    with pytest.raises(ValueError, match=r"effective_radius_um .*finite number > 0"):
        spine_capacity_n(radius, MATERIALS["basalt"])
    with pytest.raises(ValueError, match="effective_radius_um"):
        spine_capacity_n(np.array([20.0, radius]), MATERIALS["basalt"])


def test_effective_radius_refuses_bad_radii_but_takes_a_flat_asperity() -> None:
    assert effective_radius_um(25.0, math.inf) == pytest.approx(25.0)
    with pytest.raises(ValueError, match="tip_radius_um"):
        effective_radius_um(0.0, 100.0)
    with pytest.raises(ValueError, match="asperity_radius_um"):
        effective_radius_um(25.0, -100.0)


@pytest.mark.parametrize(("argument", "value"), [
    ("tip_radius_um", 0.0), ("tip_radius_um", -25.0), ("tip_radius_um", math.nan),
    ("correlation_length_um", 0.0), ("correlation_length_um", -5.0), ("rms_um", 0.0),
    ("rms_um", math.inf), ("drag_um", math.inf), ("drag_um", -1.0), ("friction", math.nan),
    ("friction", -0.1), ("hold_threshold_n", math.nan), ("seed", -1), ("spacing_um", 0.0),
    ("grid_points", 1), ("spines", 0), ("spines", 2.5), ("spines", True), ("load_angle_deg", 120.0),
    ("load_angle_deg", -90.0), ("load_angle_deg", math.nan), ("form", "hertzian"),
])
def test_from_surface_names_the_bad_argument(argument: str, value: object) -> None:
    # Before: ZeroDivisionError (tip or correlation length 0), "math domain error" (negative),
    # OverflowError (infinite drag), 2.5 spines truncated to 2, psi_load 120 all-zero capacities.
    arguments = {**SURFACE, argument: value}
    with pytest.raises(ValueError, match=rf"^{argument} {value!r}"):
        GripCapacityModel.from_surface(**arguments)


def test_from_heights_refuses_non_finite_heights() -> None:
    # Before: 0 N everywhere and numpy's "invalid value encountered in cast" warning.
    z = height_field(100.0, 100.0, (64, 64), 5.0, seed=1)
    assert GripCapacityModel.from_heights(z, 5.0, "basalt", 25.0, 10).catch_fraction > 0
    for bad in (math.nan, math.inf):
        broken = z.copy()
        broken[3, 5] = bad
        with pytest.raises(ValueError, match=r"heights_um: 1 of 4096 heights are not finite .*\(3, 5\)"):
            GripCapacityModel.from_heights(broken, 5.0, "basalt", 25.0, 10)
        with pytest.raises(ValueError, match="heights_um"):
            engage(broken, 5.0, 25.0, friction=0.3, load_angle_deg=0.0)


def test_spines_must_be_an_integer_everywhere() -> None:
    z = height_field(100.0, 100.0, (64, 64), 5.0, seed=1)
    with pytest.raises(ValueError, match=r"^spines 2\.5: must be an integer >= 1"):
        GripCapacityModel.from_heights(z, 5.0, "basalt", 25.0, 2.5)
    model = GripCapacityModel.from_heights(z, 5.0, "basalt", 25.0, np.int64(3))
    assert model.spines == 3 and type(model.spines) is int
    with pytest.raises(ValueError, match="spines"):
        GripCapacityModel(2.5, model.landing_capacity_n, 1.0, model.grippable_fraction)


def test_a_pull_steeper_than_the_friction_cone_holds_nowhere_but_is_in_range() -> None:
    # eq. 5: psi < 90 deg on any traced surface, so nothing holds once psi_load >= arctan(mu);
    # that is the model's answer (documented in engage), while |psi_load| >= 90 is refused.
    z = height_field(100.0, 100.0, (128, 128), 2.5, seed=1)
    limit = math.degrees(math.atan(0.3))
    below = GripCapacityModel.from_heights(z, 2.5, "basalt", 25.0, 10, load_angle_deg=-10.0)
    beyond = GripCapacityModel.from_heights(z, 2.5, "basalt", 25.0, 10, load_angle_deg=limit + 0.5)
    assert below.catch_fraction > 0
    assert beyond.catch_fraction == 0.0 and beyond.draw(np.random.default_rng(0)) == 0.0
    for angle in (90.0, 120.0, -95.0):
        with pytest.raises(ValueError, match=rf"^load_angle_deg {angle!r}: must be > -90 and < 90"):
            engage(z, 2.5, 25.0, friction=0.3, load_angle_deg=angle)
    with pytest.raises(ValueError, match="load_angle_rad"):
        minimum_grip_angle(math.radians(120.0), 0.3)


def test_from_heights_refuses_an_engagement_made_for_other_settings() -> None:
    z = height_field(100.0, 100.0, (64, 64), 5.0, seed=1)
    engagement = engage(z, 5.0, 25.0, friction=0.3, load_angle_deg=0.0)
    with pytest.raises(ValueError, match="friction or load_angle_deg"):
        GripCapacityModel.from_heights(z, 5.0, "basalt", 25.0, 10, friction=0.6, engagement=engagement)
    with pytest.raises(ValueError, match="surface"):
        GripCapacityModel.from_heights(z[:32], 5.0, "basalt", 25.0, 10, engagement=engagement)


def test_a_patch_far_shorter_than_its_correlation_length_is_refused() -> None:
    # Every non-zero wavenumber's spectrum underflows to 0: the heights came out NaN (0 / 0).
    with pytest.raises(ValueError, match=r"^correlation_length_um 100\.0: far longer than the patch"):
        height_field(10.0, 100.0, (64, 64), 1e-3, seed=1)


def test_a_huge_finite_drag_reaches_across_the_patch() -> None:
    # floor(drag / spacing) used to be cast to int: OverflowError once the quotient overflowed.
    z = height_field(20.0, 4.0, (64, 64), 0.5, seed=2)
    huge = GripCapacityModel.from_heights(z, 0.5, "basalt", 2.0, 10, drag_um=1e308)  # 2e308 steps: inf
    across = GripCapacityModel.from_heights(z, 0.5, "basalt", 2.0, 10, drag_um=63 * 0.5)  # a whole row
    assert 0 < huge.catch_fraction == across.catch_fraction


# --- CLI -------------------------------------------------------------------------------------


def test_cli_writes_the_figure_and_json(tmp_path, capsys) -> None:
    out = tmp_path / "grip"
    code = main(["grip", "--rms-um", "100", "--correlation-um", "60", "--seed", "3", "--grid", "128",
                 "--landings", "200", "--out", str(out)])
    assert code == 0
    assert (out / "fig3_grip.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((out / "grip.json").read_text())
    assert data["rms_um"] == 100.0 and data["correlation_length_um"] == 60.0
    radii = [tip["r_s_um"] for tip in data["tips"]]
    assert {10.0, 50.0, 100.0} <= set(radii)
    for tip in data["tips"]:
        c = tip["capacity_n"]
        assert 0 <= tip["grippable_fraction"] <= 1 and c["p5"] <= c["p50"] <= c["p95"]
    assert "grippable" in capsys.readouterr().out


def test_cli_reads_a_profile(tmp_path) -> None:
    profile = tmp_path / "p.toml"
    profile.write_text("[surface]\nrms_um = 90.0\ncorrelation_length_um = 70.0\nmaterial = 'granite'\n")
    assert main(["grip", str(profile), "--grid", "64", "--landings", "50", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "grip.json").read_text())
    assert data["material"] == "granite" and data["correlation_length_um"] == 70.0


@pytest.mark.parametrize("bad", [["--rms-um", "-1"], ["--material", "cheese"], ["--grid", "5"],
                                 ["--tips-um", "1", "100"], ["/nonexistent/profile.toml"]])
def test_cli_rejects_bad_input_with_exit_2(tmp_path, capsys, bad: list[str]) -> None:
    assert main(["grip", *bad, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("craterhaul grip:")


@pytest.mark.parametrize(("bad", "named"), [
    (["--drag-um", "inf"], "--drag-um inf: must be a finite number >= 0"),  # was an OverflowError traceback
    (["--drag-um", "nan"], "--drag-um nan:"),
    (["--friction", "inf"], "--friction inf:"),
    (["--load-angle-deg", "120"], "--load-angle-deg 120.0: must be > -90 and < 90"),
    (["--correlation-um", "0.01"], "--correlation-um 0.01:"),  # once blamed --tips-um, which was not given
    (["--tips-um", "1", "100"], "--tips-um [1.0, 100.0]:"),
])
def test_cli_names_the_flag_in_one_line_and_writes_nothing(tmp_path, capsys, bad: list[str],
                                                           named: str) -> None:
    out = tmp_path / "x"
    assert main(["grip", *bad, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("craterhaul grip:") and named in err[0]
    assert not out.exists()  # checked before the output directory is made


def test_cli_names_the_profile_field_or_the_flag_the_bad_value_came_from(tmp_path, capsys) -> None:
    profile = tmp_path / "p.toml"
    profile.write_text("[surface]\nmaterial = 'cheese'\ntip_radius_um = 1.0\n")
    out = tmp_path / "x"
    assert main(["grip", str(profile), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("craterhaul grip: surface.material = 'cheese': must be one of basalt,")
    assert "--material" not in err
    assert main(["grip", str(profile), "--material", "granit", "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith("craterhaul grip: --material 'granit': must be one of")
    # The profile's tip is among the default tips: name it, not --tips-um, which was not given.
    assert main(["grip", str(profile), "--material", "granite", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "surface.tip_radius_um = 1.0" in err and "--tips-um [" not in err
    assert not out.exists()
