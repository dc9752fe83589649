"""The eq. 9 hop optimizer: boundary conditions, thrust bound, the analytic minimum effort."""

from __future__ import annotations

import numpy as np
import pytest

from craterhaul.model import PhysicalConstants
from craterhaul.profile import profile_from_dict
from craterhaul.terrain import Terrain
from fsw.hop import TETHER_SMOOTHING_M, HopInfeasible, HopOptimizer, analytic_minimum_effort

CONSTANTS = PhysicalConstants.from_profile(profile_from_dict({}))


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
@pytest.mark.parametrize("distance, duration", [(1.0, 1.5), (0.3, 1.0), (2.0, 3.0)])
def test_free_point_mass_matches_the_analytic_minimum_effort(distance, duration, solver):
    optimizer = HopOptimizer(CONSTANTS, thrust_max=100.0, duration=duration, intervals=40, clearance=0.0,
                             tether=False, native=False, solver=solver)
    plan = optimizer.solve([0.0, 0.0, 0.0], [0.3 * distance, 0.954 * distance, 0.0], [0, 0, 0], warm=False)
    assert plan.solver == solver
    expected = analytic_minimum_effort(distance * np.hypot(0.3, 0.954), duration, CONSTANTS.gravity,
                                       CONSTANTS.robot_mass)
    # Piecewise-constant thrust over 40 intervals costs a little more than the continuous optimum.
    assert plan.effort == pytest.approx(expected, rel=2e-3)
    assert plan.effort >= expected * (1 - 1e-6)


def test_tethered_hop_meets_its_boundary_conditions_and_thrust_bound():
    optimizer = HopOptimizer(CONSTANTS, thrust_max=15.0, duration=1.5, intervals=20, clearance=0.1, native=False)
    start, target, node = np.array([4.04, 3.80, 0.0]), np.array([4.05, 4.09, 0.0]), np.array([3.5, 2.87, 0.0])
    plan = optimizer.solve(start, target, node, warm=False)
    np.testing.assert_allclose(plan.states[0, :3], start, atol=1e-6)
    np.testing.assert_allclose(plan.states[-1, :3], target, atol=1e-6)
    np.testing.assert_allclose(plan.states[[0, -1], 3:], 0.0, atol=1e-6)
    assert np.max(np.linalg.norm(plan.thrust, axis=1)) <= 15.0 * (1 + 1e-6)
    # The hop leaves the ground at mid-flight by at least the clearance.
    assert plan.states[len(plan.states) // 2, 2] >= 0.1 - 1e-6
    # The tether (taut at landing) costs effort beyond the free hop.
    free = analytic_minimum_effort(np.linalg.norm(target - start), 1.5, CONSTANTS.gravity, CONSTANTS.robot_mass)
    assert plan.effort > free


def test_ipopt_confirms_fatrops_hop_is_an_optimum_of_the_same_nlp():
    # The NLP is not convex (tether, clearance floor): from one guess the two solvers may settle in
    # different local minima. What must hold: IPOPT started at fatrop's answer stays there.
    args = ([4.04, 3.80, 0.0], [4.05, 4.09, 0.0], [3.5, 2.87, 0.0])
    fatrop = HopOptimizer(CONSTANTS, 15.0, 1.5, 20, 0.1, native=False)
    plan = fatrop.solve(*args)
    assert plan.solver == "fatrop"
    ipopt = fatrop._solvers.ipopt(warm=True)
    answer = ipopt(x0=fatrop._previous["x"], lam_g0=fatrop._previous["lam_g"], lam_x0=fatrop._previous["lam_x"],
                   p=np.concatenate(args), lbg=fatrop._lbg, ubg=fatrop._ubg)
    assert ipopt.stats()["success"] and ipopt.stats()["iter_count"] <= 6  # the barrier re-converging
    assert float(answer["f"]) == pytest.approx(plan.effort, rel=1e-6)
    np.testing.assert_allclose(np.asarray(answer["x"]).ravel(), fatrop._previous["x"], atol=1e-4)


def test_ipopt_warm_start_gives_a_valid_hop_as_good_as_cold():
    optimizer = HopOptimizer(CONSTANTS, thrust_max=15.0, duration=1.5, intervals=20, clearance=0.1, native=False,
                             solver="ipopt")
    node = np.array([3.5, 2.87, 0.0])
    optimizer.solve([4.04, 3.80, 0.0], [4.05, 4.09, 0.0], node, warm=False)
    warm = optimizer.solve([4.05, 3.82, 0.0], [4.05, 4.10, 0.0], node, warm=True)
    cold = HopOptimizer(CONSTANTS, 15.0, 1.5, 20, 0.1, native=False, solver="ipopt").solve(
        [4.05, 3.82, 0.0], [4.05, 4.10, 0.0], node, warm=False)
    # With the tether and the clearance floor the problem is not convex: a warm start may settle in a
    # neighbouring local minimum. It must still meet every constraint and cost about the same.
    np.testing.assert_allclose(warm.states[-1, :3], [4.05, 4.10, 0.0], atol=1e-6)
    assert np.max(np.linalg.norm(warm.thrust, axis=1)) <= 15.0 * (1 + 1e-6)
    assert warm.effort == pytest.approx(cold.effort, rel=0.02)


def test_infeasible_hop_is_reported_not_returned():
    # fatrop fails, then IPOPT (the fallback) says why. The landing itself could be held (its node up-slope, the
    # tether balancing the weight along the slope there), so the hop is what is infeasible, not the landing.
    c = CONSTANTS
    optimizer = HopOptimizer(c, thrust_max=0.5, duration=1.0, intervals=20, clearance=0.1, native=False)
    node = [0.0, 3.0 + c.tether_rest_length + c.robot_mass * c.gravity * np.sin(c.slope) / c.tether_stiffness, 0.0]
    assert optimizer.landing_hold_need(np.array([0.0, 3.0, 0.0]), np.array(node))[0] < 1e-9
    with pytest.raises(HopInfeasible, match=r"\|T\| <= 0.5 N: IPOPT says"):
        optimizer.solve([0.0, 0.0, 0.0], [0.0, 3.0, 0.0], node, warm=False)


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_native_nlp_gives_the_same_hop_as_the_interpreted_one(solver):
    import time

    from fsw import hop

    native = HopOptimizer(CONSTANTS, thrust_max=15.0, duration=1.5, intervals=10, clearance=0.1, native=True,
                          solver=solver)
    deadline = time.monotonic() + 120
    while not native._solvers.native and time.monotonic() < deadline:
        time.sleep(0.2)  # the native build runs in the background
    if not native._solvers.native and hop.shared_library("probe", lambda p: p.write_text("int x;")) is None:
        pytest.skip("no C compiler on this machine")
    assert native._solvers.native
    args = ([4.04, 3.80, 0.0], [4.05, 4.09, 0.0], [3.5, 2.87, 0.0])
    twin = native._build()  # an interpreted build of the same problem
    interpreted = twin.fatrop if solver == "fatrop" else twin.ipopt(warm=False)
    expected = interpreted(x0=native._initial_guess(np.array(args[0]), np.array(args[1])),
                         p=np.concatenate(args), lbg=twin.lbg, ubg=twin.ubg)
    plan = native.solve(*args, warm=False)
    assert plan.solver == solver
    assert plan.effort == pytest.approx(float(expected["f"]), rel=1e-9)


def test_a_native_build_stopped_at_exit_leaves_no_compiler_and_no_temporary_file(tmp_path):
    """A short run (a test, a mission) often ends while a background build still runs."""
    import os
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    from craterhaul.native import shared_library

    if shared_library("probe", lambda p: p.write_text("int x;")) is None:
        pytest.skip("no C compiler")
    temporary, cache = tmp_path / "tmp", tmp_path / "cache"
    temporary.mkdir()
    code = textwrap.dedent("""
        import threading, time
        from craterhaul import native
        source = "".join(f"double f{i}(double x) {{ return x * {i} + 1.0 / (x + {i}); }}\\n" for i in range(40000))
        threading.Thread(target=native.shared_library, args=("slow", lambda p: p.write_text(source)),
                         daemon=True).start()
        deadline = time.monotonic() + 60
        while not native._running and time.monotonic() < deadline:  # until the compiler runs: then exit
            time.sleep(0.01)
        assert native._running, "the compiler never started"
    """)
    environment = {**os.environ, "TMPDIR": str(temporary), "CRATERHAUL_CACHE": str(cache)}
    subprocess.run([sys.executable, "-c", code], env=environment, check=True, timeout=60,
                   cwd=Path(__file__).resolve().parents[1])
    assert list(temporary.iterdir()) == []
    assert [path.name for path in (cache / "craterhaul" / "native").iterdir() if not path.name.endswith(".lock")] == []
    running = subprocess.run(["pgrep", "-f", str(temporary)], capture_output=True, text=True).stdout
    assert running == ""


# --- API misuse: a clear ValueError up front (these used to hang in the solver or fail obscurely) ---

GOOD_HOP = ([4.04, 3.80, 0.0], [4.05, 4.09, 0.0], [3.5, 2.87, 0.0])


@pytest.mark.timeout(60, method="thread")  # without the checks these spin in the solver: fail, do not hang
@pytest.mark.parametrize("keyword, value, expected", [
    ("thrust_max", -5.0, r"thrust_max = -5\.0: must be a finite number > 0"),
    ("thrust_max", 0.0, "thrust_max = 0.0"),
    ("thrust_max", float("nan"), "thrust_max = nan"),
    ("duration", 0.0, r"duration = 0\.0: must be a finite number > 0"),
    ("duration", float("inf"), "duration = inf"),
    ("intervals", 0, r"intervals = 0: must be an integer >= 1"),
    ("intervals", 2.5, "intervals = 2.5"),
    ("clearance", float("nan"), "clearance = nan"),
    ("clearance", -0.1, "clearance = -0.1"),
])
def test_bad_optimizer_settings_are_refused_up_front(keyword, value, expected):
    settings = {"thrust_max": 15.0, "duration": 1.5, "intervals": 10, "clearance": 0.1, **{keyword: value}}
    with pytest.raises(ValueError, match=expected):
        HopOptimizer(CONSTANTS, native=False, **settings)


@pytest.fixture(scope="module")
def small_optimizer():
    return HopOptimizer(CONSTANTS, thrust_max=15.0, duration=1.5, intervals=10, clearance=0.1, native=False)


@pytest.mark.timeout(60, method="thread")
@pytest.mark.parametrize("which", [0, 1, 2])
@pytest.mark.parametrize("value, expected", [
    ([float("nan"), 4.3, 0.0], "must be finite"),
    ([1.0, float("inf"), 0.0], "must be finite"),
    ([4.0, 4.3], r"must be a 3-vector \(x, y, z\), not shape \(2,\)"),
    ([[4.0, 4.3, 0.0]], r"not shape \(1, 3\)"),
    ("here", "must be a 3-vector of numbers"),
])
def test_bad_positions_are_refused_before_the_solver(small_optimizer, which, value, expected):
    from fsw.hop import HopInputError

    args = list(GOOD_HOP)
    args[which] = value
    name = ("start", "target", "node")[which]
    with pytest.raises(HopInputError, match=rf"^{name} = .*{expected}") as caught:
        small_optimizer.solve(*args)
    # A ValueError for callers, and a HopInfeasible: what the flight software already treats as a failed hop.
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, HopInfeasible)


def test_target_below_the_surface_is_refused_but_contact_depth_is_not(small_optimizer):
    from fsw.hop import TARGET_DEPTH_TOLERANCE_M, HopInputError

    start, target, node = GOOD_HOP
    with pytest.raises(HopInputError, match=r"target = \[4\.05, 4\.09, -1\.0\]: z is 1 m below the surface"):
        small_optimizer.solve(start, [4.05, 4.09, -1.0], node)
    with pytest.raises(HopInputError, match="below the surface"):
        small_optimizer.solve(start, [4.05, 4.09, -2 * TARGET_DEPTH_TOLERANCE_M], node)
    # A resting robot sits its contact penetration (under a millimetre) below the plane: still a hop.
    plan = small_optimizer.solve(start, [4.05, 4.09, -0.001], node, warm=False)
    np.testing.assert_allclose(plan.states[-1, :3], [4.05, 4.09, -0.001], atol=1e-6)


def test_flight_software_goes_safe_on_a_nan_estimate_instead_of_raising():
    """The flight software passes its estimate straight to solve: a diverged one must end in SAFE."""
    from fsw.flight_software import RobotFlightSoftware

    profile = profile_from_dict({})
    optimizer = HopOptimizer(CONSTANTS, profile.robots.thrust_max_n, profile.hop.duration_s, 10,
                             profile.hop.clearance_m, native=False)
    software = RobotFlightSoftware(profile, 0, [0.0, 0.0, 0.0], hop_optimizer=optimizer)
    software.estimator.ekf.x[0] = np.nan
    assert software.commander.plan_hop(now=1.0) is False  # a failed hop, not an exception out of step
    assert software.plan is None
    assert any(severity == "CRITICAL" and "start = [nan" in text for severity, text in software.events)


# --------------------------------------------------------------------------------------------
# Hops over a terrain (the robot's belief of the ground)


def _hill_terrain(peak_m: float = 0.3) -> Terrain:
    """A Gaussian hill (sigma 0.2 m) of `peak_m` at (0, 0.5), on a 2 m x 2 m grid of 2 cm cells."""
    xs = np.arange(-1.0, 1.0 + 1e-9, 0.02)
    ys = np.arange(-0.5, 1.5 + 1e-9, 0.02)
    x, y = np.meshgrid(xs, ys)
    heights = peak_m * np.exp(-(x**2 + (y - 0.5) ** 2) / (2 * 0.2**2))
    return Terrain(heights, 0.02, origin_m=(-1.0, -0.5), source="hill")


def test_a_hop_over_a_hill_clears_the_ground_along_its_line_and_ends_at_its_target():
    terrain = _hill_terrain()
    optimizer = HopOptimizer(CONSTANTS, thrust_max=30.0, duration=1.5, intervals=20, clearance=0.1, tether=False,
                             native=False, terrain=terrain)
    start, target = np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    plan = optimizer.solve(start, target, [0, 0, 0])
    times = plan.times
    floor = 0.1 * 4 * times * (1.5 - times) / 1.5**2
    relief = terrain.height(np.zeros_like(times), times / 1.5)  # the straight line's relief, as the NLP sees it
    assert np.all(plan.states[1:-1, 2] >= relief[1:-1] + floor[1:-1] - 1e-6)
    # Over the hill's top (0.3 m at mid-hop) the robot is at least the clearance above it: the plane's hop is not.
    assert plan.states[len(times) // 2, 2] >= 0.3 + 0.1 - 1e-6
    np.testing.assert_allclose(plan.states[-1, :3], target, atol=1e-6)
    np.testing.assert_allclose(plan.states[-1, 3:], 0.0, atol=1e-6)
    plane = HopOptimizer(CONSTANTS, thrust_max=30.0, duration=1.5, intervals=20, clearance=0.1, tether=False,
                         native=False).solve(start, target, [0, 0, 0])
    assert plane.states[len(times) // 2, 2] < 0.3


def test_over_a_flat_terrain_the_hop_is_the_planes():
    flat = Terrain(np.zeros((11, 11)), 0.5, origin_m=(0.0, 0.0), source="flat")
    start, target, node = np.array([4.04, 3.80, 0.0]), np.array([4.05, 4.09, 0.0]), np.array([3.5, 2.87, 0.0])
    hops = [HopOptimizer(CONSTANTS, thrust_max=15.0, duration=1.5, intervals=20, clearance=0.1, native=False,
                         terrain=terrain).solve(start, target, node) for terrain in (None, flat)]
    np.testing.assert_allclose(hops[1].states, hops[0].states, atol=1e-7)
    np.testing.assert_allclose(hops[1].thrust, hops[0].thrust, atol=1e-6)


def test_a_landing_the_thrust_cannot_hold_against_the_tether_is_infeasible_with_its_reason():
    # Robot at the origin, its node 1.8 m up the slope: eq. 2 gives k (1.8 - l0) up-slope, the weight m g sin(theta)
    # down it; holding needs the difference, along the surface.
    c = CONSTANTS
    need = c.tether_stiffness * (1.8 - c.tether_rest_length) - c.robot_mass * c.gravity * np.sin(c.slope)
    optimizer = HopOptimizer(c, thrust_max=need * 0.99, duration=1.5, intervals=10, clearance=0.1, native=False)
    assert optimizer.landing_hold_need(np.zeros(3), np.array([0.0, 1.8, 0.0]))[0] == pytest.approx(need, rel=1e-9)
    with pytest.raises(HopInfeasible, match=r"landing at \[0\.0, 0\.0\] cannot be held: the tether pulls"):
        optimizer.solve([0.0, -0.3, 0.0], [0.0, 0.0, 0.0], [0.0, 1.8, 0.0])
    held = HopOptimizer(c, thrust_max=need * 1.01, duration=1.5, intervals=10, clearance=0.1, native=False)
    held.check_landing_hold(np.zeros(3), np.array([0.0, 1.8, 0.0]))  # within the limit: no error


def test_a_hop_whose_line_leaves_the_terrain_map_is_infeasible():
    optimizer = HopOptimizer(CONSTANTS, thrust_max=30.0, duration=1.5, intervals=10, clearance=0.1, tether=False,
                             native=False, terrain=_hill_terrain())
    with pytest.raises(HopInfeasible, match="leaves the terrain's map"):
        optimizer.solve([0.0, 1.2, 0.0], [0.0, 1.8, 0.0], [0, 0, 0])


def _slack_geometry():
    """A robot 1.05 m below its node on a flat terrain (taut: l0 = 1 m), hopping 0.4 m straight away from it;
    the payload will rest 0.3 m nearer the landing (dragged along)."""
    flat = Terrain(np.zeros((11, 11)), 0.5, origin_m=(0.0, 0.0), source="flat")
    optimizer = HopOptimizer(CONSTANTS, thrust_max=15.0, duration=1.5, intervals=20, clearance=0.1, native=False,
                             terrain=flat)
    node, start, target = np.array([2.5, 1.0, 0.0]), np.array([2.5, 2.05, 0.0]), np.array([2.5, 2.45, 0.0])
    return optimizer, node, start, target, np.array([2.5, 1.3, 0.0])


def test_the_retry_of_a_hop_that_drags_the_payload_keeps_its_tether_taut_and_does_not_swing_back():
    optimizer, node, start, target, landing_node = _slack_geometry()
    # The tether to the node not moved would pull k (1.45 - l0) = 9 N at the target, at the landing's rest 3 N.
    assert optimizer.drags_payload(target, node, landing_node)
    assert optimizer.node_models(target, node, landing_node) == ["held", "dragged", "landed"]
    assert optimizer.node_models(target, node, landing_node, retry=True) == ["dragged", "landed", "held"]
    assert optimizer.held_pulls(target, node, landing_node) == pytest.approx(
        (CONSTANTS.tether_stiffness * 0.45, CONSTANTS.tether_stiffness * 0.15), rel=1e-9)
    # 9 N held is more than 1.5 |T|max of a 5 N robot: the dragged node first, retry or not.
    weak = HopOptimizer(CONSTANTS, thrust_max=5.0, duration=1.5, intervals=20, clearance=0.1, native=False,
                        terrain=optimizer.terrain)
    assert weak.node_models(target, node, landing_node) == ["dragged", "landed", "held"]
    plan = optimizer.solve(start, target, node, landing_node=landing_node, retry=True)
    assert plan.node_model == "dragged"
    fractions = plan.times / plan.duration
    nodes = node + (3 * fractions**2 - 2 * fractions**3)[:, None] * (landing_node - node)  # the NLP's node
    lengths = np.linalg.norm(plan.states[:, :3] - nodes, axis=1)
    assert np.all(lengths[1:-1] >= CONSTANTS.tether_rest_length - TETHER_SMOOTHING_M - 1e-6)
    assert plan.states[:, 1].min() > start[1] - 0.03  # no run-up towards the payload
    np.testing.assert_allclose(plan.states[-1, :3], target, atol=1e-6)
    # Held (the payload assumed to stay), the same hop is a slingshot: back 0.2 m on a slack tether, then out.
    held = optimizer.solve(start, target, node)
    assert held.node_model == "held"
    assert held.states[:, 1].min() < start[1] - 0.1
    assert np.linalg.norm(held.states[:, :3] - node, axis=1).min() < CONSTANTS.tether_rest_length - 0.05


def test_a_hop_towards_the_payload_holds_its_node_first_even_on_a_retry():
    optimizer, node, start, target, _ = _slack_geometry()
    # Hopping 0.4 m towards the node: the tether goes slack, nothing drags the payload, the paper's model first.
    towards = np.array([2.5, 1.65, 0.0])
    assert not optimizer.drags_payload(towards, node, np.array([2.5, 0.9, 0.0]))
    assert optimizer.node_models(towards, node, np.array([2.5, 0.9, 0.0]), retry=True) == \
        ["held", "dragged", "landed"]
    assert optimizer.node_models(towards, node, node) == ["held"]
