"""The plant draws each grip's capacity from the surface named in the profile (issue 3 wiring)."""

from __future__ import annotations

import numpy as np

from craterhaul.profile import profile_from_dict
from sim_hil.plant import capacity_source


def _failure_fraction(rms_um: float, draws: int = 400) -> tuple[float, float]:
    profile = profile_from_dict({"grip": {"use_surface": True},
                                 "surface": {"rms_um": rms_um, "correlation_length_um": 100.0}})
    draw = capacity_source(profile)
    rng = np.random.default_rng(3)
    capacities = np.array([draw(rng) for _ in range(draws)])
    return float(np.mean(capacities <= 0.0)), float(np.median(capacities))


def test_a_smooth_patch_makes_grips_fail_more_often_than_a_rough_one():
    smooth_failures, smooth_median = _failure_fraction(60.0)
    rough_failures, rough_median = _failure_fraction(140.0)
    assert smooth_failures > rough_failures
    assert rough_median > smooth_median


def test_without_a_surface_the_capacity_is_the_profiles_constant():
    draw = capacity_source(profile_from_dict({"grip": {"capacity_n": 33.0}}))
    assert draw(np.random.default_rng(0)) == 33.0
