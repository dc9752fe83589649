"""`craterhaul grip`: microspine grip on a rough surface — the paper's Fig. 3 and a capacity table.

Takes a profile (its [surface] section) or options; options given with a profile override it.
Writes DIR/fig3_grip.png and DIR/grip.json and prints, per tip radius r_s, the grippable
fraction and the percentiles of one robot's grip capacity f_load.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from craterhaul.checks import SEED_MAX, check_flag_integer
from craterhaul.errors import UserError, one_line_errors
from craterhaul.output import check_output_path, claim_output_dir, write_json
from craterhaul.profile import ProfileError, SurfaceSection, build_section, load_profile

FIGURE_TIPS_UM = (10.0, 50.0, 100.0)  # the tip radii of the paper's Fig. 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", nargs="?", help="mission profile whose [surface] to analyse")
    parser.add_argument("--out", required=True, help="directory for fig3_grip.png and grip.json")
    parser.add_argument("--rms-um", type=float, help="RMS roughness (default: the profile's, else 100)")
    parser.add_argument("--correlation-um", type=float, help="correlation length of the roughness")
    parser.add_argument("--material", help="rock (basalt, granite, anorthosite, sandstone, regolith_breccia)")
    parser.add_argument("--tips-um", type=float, nargs="+", help="tip radii r_s to tabulate "
                        "(default: 10 50 100 and the profile's tip radius)")
    parser.add_argument("--spines", type=int, help="s, spines per robot")
    parser.add_argument("--friction", type=float, help="mu of eq. 5")
    parser.add_argument("--load-angle-deg", type=float, help="psi_load of eq. 5")
    parser.add_argument("--drag-um", type=float, help="drag distance of a spine")
    parser.add_argument("--form", choices=("hertz", "paper"), help="eq. 6 form")
    parser.add_argument("--seed", type=int, help="seed of the surface (default: mission.seed + surface.seed)")
    parser.add_argument("--grid", type=int, help="points per side of the analysed patch (64-2048)")
    parser.add_argument("--landings", type=int, default=1000,
                        help="grip attempts per tip for the percentiles")
    one_line_errors(parser, "grip")


MOST_LANDINGS = 1_000_000
MOST_TIPS = 16


# The option that overrides each [surface] field.
FLAGS = {"rms_um": "--rms-um", "correlation_length_um": "--correlation-um", "material": "--material",
         "spines": "--spines", "friction": "--friction", "load_angle_deg": "--load-angle-deg",
         "drag_um": "--drag-um", "form": "--form"}


def _settings(args: argparse.Namespace) -> tuple[SurfaceSection, int, dict[str, str]]:
    """The [surface] to analyse, its seed, and where each field came from.

    The last maps a field to what an error about its value must name: the flag if the user gave
    it, else the profile key (surface.material), which is also what a default is called.
    """
    if args.profile:
        profile = load_profile(args.profile)
        surface, seed = profile.surface, profile.mission.seed + profile.surface.seed
    else:
        surface, seed = SurfaceSection(), 1 + SurfaceSection().seed
    overrides = {name: getattr(args, flag[2:].replace("-", "_")) for name, flag in FLAGS.items()}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    for name, value in overrides.items():  # the flag within the limits its profile key has
        try:
            build_section(SurfaceSection, {name: value}, "surface")
        except ProfileError as error:
            raise UserError(str(error).replace(f"surface.{name} = ", f"{FLAGS[name]} ", 1)) from None
    surface = dataclasses.replace(surface, **overrides)
    sources = {f.name: FLAGS[f.name] if f.name in overrides else f"surface.{f.name}"
               for f in dataclasses.fields(SurfaceSection)}
    check_flag_integer("--seed", args.seed, 0, SEED_MAX)
    if args.seed is not None:
        seed = args.seed
    return surface, seed, sources


def _named(sources: dict[str, str], field: str, value: Any) -> str:
    """`--flag VALUE` for a value given as an option, `surface.key = VALUE` for one from the profile."""
    source = sources[field]
    return f"{source} {value!r}" if source.startswith("--") else f"{source} = {value!r}"


def _check(surface: SurfaceSection, sources: dict[str, str], seed: int, tips: list[float],
           tips_given: bool, grid: int | None, landings: int) -> float:
    """Every setting, before anything is written; returns the grid spacing (um)."""
    from sim_hil.grip.capacity import default_spacing_um
    from sim_hil.grip.materials import MATERIALS

    for field in ("rms_um", "correlation_length_um", "spines"):
        value = getattr(surface, field)
        if not (np.isfinite(value) and value > 0):
            raise UserError(f"{_named(sources, field, value)}: must be a finite number > 0")
    check_flag_integer("--landings", landings, 1, MOST_LANDINGS)
    if surface.material not in MATERIALS:
        raise UserError(f"{_named(sources, 'material', surface.material)}: must be one of "
                        f"{', '.join(MATERIALS)}")
    if len(tips) > MOST_TIPS:
        raise UserError(f"--tips-um: {len(tips)} tip radii; at most {MOST_TIPS} at once")
    for tip in tips:  # within the limits of surface.tip_radius_um
        try:
            build_section(SurfaceSection, {"tip_radius_um": tip}, "surface")
        except ProfileError as error:
            raise UserError(str(error).replace("surface.tip_radius_um = ", "--tips-um ", 1)) from None
    if not (np.isfinite(surface.friction) and surface.friction >= 0):
        raise UserError(f"{_named(sources, 'friction', surface.friction)}: must be a finite number >= 0")
    if not -90 < surface.load_angle_deg < 90:
        raise UserError(f"{_named(sources, 'load_angle_deg', surface.load_angle_deg)}: "
                        "must be > -90 and < 90")
    if not (np.isfinite(surface.drag_um) and surface.drag_um >= 0):
        raise UserError(f"{_named(sources, 'drag_um', surface.drag_um)}: must be a finite number >= 0")
    if grid is not None and not 64 <= grid <= 2048:
        raise UserError(f"--grid {grid!r}: must be between 64 and 2048")
    spacing = default_spacing_um(surface.correlation_length_um, tips)
    # The dilation costs (r_s / step)^2 per point: one grid cannot serve tips 50x apart.
    if max(tips) / spacing > 48:
        named = (f"--tips-um {tips!r}" if tips_given else
                 f"the tips {tips!r} (10 50 100 and {_named(sources, 'tip_radius_um', surface.tip_radius_um)})")
        correlation = _named(sources, "correlation_length_um", surface.correlation_length_um)
        raise UserError(f"{named}: the largest tip is over 48 grid steps of {spacing:g} um (set by the "
                        f"smallest tip and {correlation}); analyse them separately with --tips-um")
    return spacing


def _figure(path: Path, heights: np.ndarray, spacing_um: float, engagements: dict[float, Any],
            surface: SurfaceSection) -> None:
    import matplotlib.pyplot as plt

    fig = grip_figure(heights, spacing_um, engagements, surface)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def grip_figure(heights: np.ndarray, spacing_um: float, engagements: dict[float, Any], surface: SurfaceSection):
    """The rough surface (a colour map, with its colour bar) and the tips' traced profiles along its busiest
    section, every mark in a legend and lengths in µm and mm (the caller saves and closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ny, nx = heights.shape
    extent_mm = [0, nx * spacing_um / 1000, 0, ny * spacing_um / 1000]
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.6]})
    contour = left.contourf(heights, levels=16, cmap="terrain", extent=extent_mm, origin="lower")
    fig.colorbar(contour, ax=left, label="height (µm)")
    # Show the section (a row, along the load) and window of about eight correlation lengths that
    # hold the most grip points, so the dots of Fig. 3 are visible even when grip points are rare.
    width = min(nx, max(64, int(8 * surface.correlation_length_um / spacing_um)))
    hits = sum(e.grippable.astype(float) for e in engagements.values())
    window_counts = np.stack([np.convolve(np.concatenate([r, r[:width - 1]]), np.ones(width), "valid")
                              for r in hits])
    row, start = np.unravel_index(int(np.argmax(window_counts)), window_counts.shape)
    columns = (start + np.arange(width)) % nx
    left.axhline(extent_mm[3] * row / ny, color="k", lw=0.8, ls="--", label="section (along the load)")
    left.plot([start * spacing_um / 1000, (start + width) * spacing_um / 1000],
              [extent_mm[3] * row / ny] * 2, color="r", lw=2, label="window drawn on the right")
    left.set(xlabel="x, loading direction (mm)", ylabel="y (mm)", aspect="equal",
             title=f"RMS {surface.rms_um:g} µm, correlation {surface.correlation_length_um:g} µm")
    left.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)
    x_um = (start + np.arange(width)) * spacing_um
    right.plot(x_um, heights[row, columns], color="k", lw=1.2, label="surface")
    for (radius, engagement), colour in zip(engagements.items(), ("tab:red", "tab:blue", "tab:green"),
                                            strict=False):
        traced = engagement.traced_um[row, columns]
        grips = engagement.grippable[row, columns]
        right.plot(x_um, traced, color=colour, lw=1,
                   label=f"tip centre, r_s = {radius:g} µm ({engagement.grippable_fraction:.2%} grippable)")
        right.plot(x_um[grips], traced[grips], "o", color=colour, ms=4)
    psi_min_deg = np.degrees(engagement.psi_min_rad)
    right.plot([], [], "o", color="0.4", ms=4, label=f"grip point: ψ ≥ ψ_min = {psi_min_deg:.0f}°")
    right.set(xlabel="x along the section, loading direction (µm)", ylabel="height (µm)",
              title="tip-centre profiles along the section")
    right.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig


def run(args: argparse.Namespace) -> int:
    from sim_hil.grip.capacity import GripCapacityModel, default_grid_points
    from sim_hil.grip.engagement import engage
    from sim_hil.grip.surface import height_field

    surface, seed, sources = _settings(args)
    tips = list(args.tips_um) if args.tips_um else sorted({*FIGURE_TIPS_UM, surface.tip_radius_um})
    check_output_path(args.out)
    spacing = _check(surface, sources, seed, tips, bool(args.tips_um), args.grid, args.landings)
    out = claim_output_dir(args.out, "grip")  # an earlier run here is moved aside, never overwritten

    # 512 points a side keep the 100 um tip (40 grid steps of radius at 2.5 um) to about a second.
    grid = args.grid or default_grid_points(surface.correlation_length_um, spacing, surface.drag_um, 512)
    heights = height_field(surface.rms_um, surface.correlation_length_um, (grid, grid), spacing, seed)
    rows, engagements = [], {}
    for radius in tips:
        engagement = engage(heights, spacing, radius, friction=surface.friction,
                            load_angle_deg=surface.load_angle_deg)
        model = GripCapacityModel.from_heights(
            heights, spacing, surface.material, radius, surface.spines, friction=surface.friction,
            load_angle_deg=surface.load_angle_deg, drag_um=surface.drag_um, form=surface.form,
            hold_threshold_n=surface.hold_threshold_n, engagement=engagement)
        if radius in FIGURE_TIPS_UM:
            engagements[radius] = engagement
        caught = model.landing_capacity_n[model.landing_capacity_n > 0]
        rows.append({"r_s_um": radius, "grippable_fraction": model.grippable_fraction,
                     "catch_fraction": model.catch_fraction,
                     "spine_capacity_median_n": float(np.median(caught)) if caught.size else 0.0,
                     "failure_probability": model.failure_probability(args.landings, seed),
                     "capacity_n": model.percentiles((5, 50, 95), args.landings, seed)})
    if not engagements:
        engagements = {r: engage(heights, spacing, r, friction=surface.friction,
                                 load_angle_deg=surface.load_angle_deg) for r in FIGURE_TIPS_UM}
    _figure(out / "fig3_grip.png", heights, spacing, engagements, surface)

    result = {"rms_um": surface.rms_um, "correlation_length_um": surface.correlation_length_um,
              "sample_rms_um": float(heights.std()), "material": surface.material,
              "spines": surface.spines, "friction": surface.friction,
              "load_angle_deg": surface.load_angle_deg, "drag_um": surface.drag_um, "form": surface.form,
              "hold_threshold_n": surface.hold_threshold_n, "seed": seed, "grid": grid,
              "spacing_um": spacing, "landings": args.landings, "tips": rows}
    write_json(out / "grip.json", result)

    print(f"surface: RMS {surface.rms_um:g} um, correlation {surface.correlation_length_um:g} um, "
          f"{surface.material}, {grid}x{grid} at {spacing:g} um, seed {seed}; "
          f"{surface.spines} spines, mu {surface.friction:g}, psi_load {surface.load_angle_deg:g} deg")
    print(f"{'r_s um':>7} {'grippable':>9} {'catch':>6} {'f_max N':>8} {'fail':>5} "
          f"{'f_load p5':>9} {'p50':>7} {'p95':>7}")
    for r in rows:
        c = r["capacity_n"]
        print(f"{r['r_s_um']:7g} {r['grippable_fraction']:9.4f} {r['catch_fraction']:6.3f} "
              f"{r['spine_capacity_median_n']:8.3f} {r['failure_probability']:5.2f} "
              f"{c['p5']:9.2f} {c['p50']:7.2f} {c['p95']:7.2f}")
    print(f"wrote {out / 'fig3_grip.png'} and {out / 'grip.json'}")
    return 0
