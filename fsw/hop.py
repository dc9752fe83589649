"""Hop trajectory optimization, the paper's eq. 9, with CasADi (fatrop by default, or IPOPT).

    min  integral of |T|^2 dt
    s.t. m_r r'' = f_t(r, r') + m_r f_g + T     (the robot released, its tether to a fixed node)
         r(0) = r_0, r(tau) = r_tau, r'(0) = r'(tau) = 0,  |T| <= T_max,
         z(t) >= clearance * 4 t (tau - t) / tau^2   (so the hop leaves the ground)

Over a terrain (`HopOptimizer(terrain=...)`, the robot's belief of the ground) the floor is the ground
itself: the relief d(x, y) sampled at the K+1 points of the straight line from start to target enters the
NLP as parameters, and z_k >= d_k + clearance * 4 t (tau - t) / tau^2 (where no hop meets it, the floor flat at
both ends, `gentle_floor`, folded into the relief parameters); the target is where the flight
software lands (its resting height). Before any solve, the landing is checked to be holdable: the eq. 2
tether pull at the target plus the robot's weight, along the surface, within |T| <= T_max, or the hop is
infeasible with that reason (instead of a landing the thrusters cannot hold). On the plane (no terrain)
the NLP is the paper's, unchanged.

The tether force is `craterhaul.model.tether_tension`, the same expression the plant integrates, but
with the constants the robot believes (`fsw.belief.RobotBelief`), which may differ from the plant's;
the payload is held still by the gripped robots during a hop, so the node is fixed (over a terrain, where
the payload moves as the team does, `HopOptimizer.node_models`: held, dragged along a taut tether, or
already at its landing rest; docs/terrain_flights.md). Direct
collocation (Hermite-Simpson) with piecewise-constant thrust, written stage by stage (x_k, T_k,
and the interval's end state v_k, with x_{k+1} = v_k) so that an optimal-control solver sees its
structure. Two interior-point solvers: fatrop (IPOPT's filter line-search method on a Riccati
recursion over the stages) solves it faster than IPOPT, whose sparse linear algebra (MUMPS) is most
of a hop's cost at this size; IPOPT is the fallback when fatrop fails (on the same NLP), and its
verdict is what an infeasible hop reports. IPOPT chosen alone solves the compact form of the same
collocation (no end-state variables: 6K variables and equalities fewer). The solvers are built
once per problem structure and reused for every hop.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

import craterhaul.model
from craterhaul.checks import check_number
from craterhaul.model import CONSTANT_NAMES, PhysicalConstants, gravity_vector, tether_tension
from craterhaul.native import library_by_recipe, recipe_of, shared_library
from craterhaul.terrain import Terrain

# Rounding of the tether's slack/taut switch for the solvers (metres of stretch); the plant is exact.
TETHER_SMOOTHING_M = 0.005
SOLVERS = ("fatrop", "ipopt")
# Per stage k < K: x_k (6), T_k (3), and for fatrop v_k (6, the state at the interval's end); then x_K.
STAGE_SIZE = {"fatrop": 15, "ipopt": 9}


# How far below the surface plane (z = 0) a hop's target may lie. A resting robot sinks by its contact
# penetration (under a millimetre for the profiles here) and an estimate wobbles by a few millimetres;
# anything deeper is inside the rock. It is refused rather than solved: the clearance floor is measured
# from the lower of start and target, so a buried target would drag the whole trajectory underground.
TARGET_DEPTH_TOLERANCE_M = 0.05


def gentle_floor(fractions: np.ndarray) -> np.ndarray:
    """A clearance floor's shape of the hop's time fraction f, 16 f^2 (1 - f)^2: 1 at mid-hop like the paper's
    4 f (1 - f), but flat at lift-off and touchdown. The paper's parabola asks for 1.3 cm of height 0.05 s after
    lift-off (a 10 m/s^2 kick for the paper's hop), which a robot whose thrust is mostly holding against its
    tether cannot add: on Mars' 3.7 m/s^2, short terrain hops under 11-12 N of tether had no solution. This one
    asks for a seventh of that kick; a terrain hop falls back to it (`HopOptimizer.solve`)."""
    return 16.0 * fractions**2 * (1.0 - fractions) ** 2


class HopInfeasible(RuntimeError):
    """No hop satisfies eq. 9's constraints; the message says which and why."""


class HopInputError(ValueError, HopInfeasible):
    """`solve` was given a position that is not a finite 3-vector (or a buried target).

    A ValueError for the caller's mistake, and a HopInfeasible too: the flight software passes its
    estimate straight in and treats a HopInfeasible as a failed hop (CRITICAL event, then SAFE and
    gripped), so a diverged (NaN) estimate ends there instead of in an exception out of `step`.
    """


@dataclass(frozen=True)
class HopPlan:
    """A solved hop: times (K+1), states (K+1 x 6: r, v), thrust (K x 3, newtons)."""

    times: np.ndarray
    states: np.ndarray
    thrust: np.ndarray
    effort: float            # integral of |T|^2 dt, N^2 s
    iterations: int
    solve_time_s: float
    solver: str = "fatrop"
    node_model: str = "held"  # over a terrain: "held", "dragged" or "landed" (`HopOptimizer.node_models`)
    floor: str = "paper"      # the clearance floor it was found under: "paper" or "gentle"

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, thrust) at time t into the hop: states interpolated, thrust held (t clamped to the
        hop; NaN is a ValueError, which min and max would pass on to an index)."""
        if t != t:
            raise ValueError(f"HopPlan.sample: t = {t!r} s must be a number")
        t = min(max(t, 0.0), self.duration)
        step = self.times[1] - self.times[0]
        k = min(int(t / step), len(self.thrust) - 1)
        fraction = (t - self.times[k]) / step
        state = (1 - fraction) * self.states[k] + fraction * self.states[k + 1]
        return state[:3], state[3:], self.thrust[k]


# A hop NLP that has not converged in this many iterations fails (the next solver, or the commander's retry
# and hold, takes over). Measured on the crater traverse (the hardest shipped hops): fatrop's successes take
# at most 54 iterations and IPOPT's, as its fallback, at most 77, while a failing solve ran to the old 300
# (0.3-0.6 s each, a sixth of the run): 150 leaves each twice the room the hardest success needed.
MAX_ITERATIONS = 150
# How much harder (N) a hop's tether may pull at the target, the payload not moved, than at the landing's rest
# before the hop counts as dragging the payload (`HopOptimizer._terrain_parameter_sets`).
DRAG_TOLERANCE_N = 1.0
# A dragging hop whose tether, the payload not moved, would pull more than this many |T|max at the target tries the
# dragged node first. On the crater traverse the held NLP failed (twice, 0.08 s each: paper and gentle floor) in 14
# of the 17 hops above 1.5 |T|max, in none below 15.8 N = 1.3 |T|max, and succeeded at up to 18.5 N.
HELD_PULL_LIMIT = 1.5
IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-7,
                 "ipopt.max_iter": MAX_ITERATIONS, "ipopt.mu_strategy": "adaptive"}
IPOPT_WARM_OPTIONS = {**IPOPT_OPTIONS, "ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-9,
                      "ipopt.warm_start_mult_bound_push": 1e-9, "ipopt.mu_init": 1e-5}


@dataclass
class _Solvers:
    """One problem structure's solvers, shared by every robot of a team in this process.

    Interpreted solvers are ready at once; the chosen solver's native build replaces them when a
    background build finishes (outside the linear algebra a solve is mostly Hessian evaluations,
    which native code does several times faster). IPOPT, when only the fallback, is built on first use,
    and goes native in the background from then on (a failing fallback runs to MAX_ITERATIONS: on the
    crater traverse these were a third of the run). Native and interpreted give the same iterates to the bit.
    """

    nlp: dict
    lbg: np.ndarray
    ubg: np.ndarray
    times: np.ndarray
    fatrop_options: dict         # fatrop's stage dimensions included, for a build from compiled functions
    fatrop: ca.Function | None = None
    ipopt_cold: ca.Function | None = None
    ipopt_warm: ca.Function | None = None
    native: bool = False
    recipe: str = ""             # what its native NLP is written from (`craterhaul.native.recipe_of`)
    builder: threading.Thread | None = None
    fallback_builder: threading.Thread | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def ipopt(self, warm: bool) -> ca.Function:
        with self.lock:
            if self.ipopt_cold is None:
                # Native wanted and on record: taken at once (the fallback's first solves ran interpreted).
                library = library_by_recipe(f"{self.recipe}_ipopt") if self.builder is not None else None
                source = self.nlp if library is None else str(library)
                self.ipopt_cold = ca.nlpsol("hop_ipopt", "ipopt", source, IPOPT_OPTIONS)
                self.ipopt_warm = ca.nlpsol("hop_ipopt_warm", "ipopt", source, IPOPT_WARM_OPTIONS)
                if library is None and self.fatrop is not None and self.builder is not None:  # fatrop's fallback
                    self.fallback_builder = threading.Thread(target=_ipopt_native, args=(self,), daemon=True,
                                                             name="hop-ipopt-build")
                    self.fallback_builder.start()
            return self.ipopt_warm if warm else self.ipopt_cold


_SOLVERS: dict[tuple, _Solvers] = {}
_SOLVERS_LOCK = threading.Lock()


class HopOptimizer:
    """Eq. 9 for one robot; build once, call `solve` for every hop."""

    def __init__(self, constants: PhysicalConstants, thrust_max: float, duration: float, intervals: int = 30,
                 clearance: float = 0.1, tether: bool = True, native: bool = True, solver: str = "fatrop",
                 terrain: Terrain | None = None):
        """`native`: build the NLP as native code in the background (cached per machine) and switch to it.
        `solver`: "fatrop" (IPOPT as its fallback) or "ipopt" alone. `terrain`: the ground the robot believes
        (slope frame), its relief the hop's floor; None: the plane z = 0."""
        if solver not in SOLVERS:
            raise ValueError(f"hop solver {solver!r}: must be one of {SOLVERS}")
        # Checked up front: a zero, negative or NaN value here does not fail, it makes the solver spin.
        check_number("thrust_max", thrust_max)
        check_number("duration", duration)
        check_number("intervals", intervals, low=1, integer=True)
        check_number("clearance", clearance, strict=False)
        thrust_max, duration, clearance = float(thrust_max), float(duration), float(clearance)
        intervals = int(intervals)
        self.constants, self.thrust_max, self.duration = constants, thrust_max, duration
        self.intervals, self.clearance, self.tether, self.solver = intervals, clearance, tether, solver
        self.terrain = terrain
        self._previous: dict[str, np.ndarray] | None = None
        # Robots of one team share the same problem structure: build its solvers once per process.
        key = (constants, thrust_max, duration, intervals, clearance, tether, solver, terrain is not None)
        with _SOLVERS_LOCK:
            if key not in _SOLVERS:
                recipe = recipe_of(key, (craterhaul.model, sys.modules[__name__]))
                # A native NLP on record is taken at once: its interpreted twin (0.18 CPU-s) is not built.
                known = library_by_recipe(f"{recipe}_fatrop") if native and solver == "fatrop" else None
                _SOLVERS[key] = self._build(known)
                _SOLVERS[key].recipe = recipe
            solvers = _SOLVERS[key]
            if native and solvers.builder is None:  # (one built for a robot that wanted none may go native later)
                solvers.builder = threading.Thread(target=_go_native, args=(solvers, solver), daemon=True,
                                                   name="hop-nlp-build")
                solvers.builder.start()
        self._solvers = solvers
        self._lbg, self._ubg, self._times = self._solvers.lbg, self._solvers.ubg, self._solvers.times
        # The taut-tether constraint's allowance that lifts it: |r - node|^2 >= 0 then.
        self._slack_free = constants.tether_rest_length ** 2 + 1.0

    def _build(self, native_library: Path | None = None) -> _Solvers:
        # The constants are folded in as numbers: the Hessian the solver evaluates is several times smaller.
        c_sym = ca.DM(self.constants.as_vector())
        c = {name: c_sym[i] for i, name in enumerate(CONSTANT_NAMES)}
        x = ca.SX.sym("x", 6)
        thrust = ca.SX.sym("T", 3)
        node = ca.SX.sym("node", 3)
        force = thrust
        if self.tether:
            tether_force, _ = tether_tension(x[:3], x[3:], node, ca.DM.zeros(3), c, smoothing=TETHER_SMOOTHING_M)
            force = force + tether_force
        acceleration = force / c["robot_mass"] + gravity_vector(c)
        ode = ca.Function("ode", [x, thrust, node], [ca.vertcat(x[3:], acceleration)])
        # Hermite-Simpson collocation with the thrust held over each interval: fourth order like RK4,
        # but no chain of nested stages, so the Hessian stays a few thousand operations.
        K = self.intervals
        h = self.duration / K
        start, target = ca.SX.sym("start", 3), ca.SX.sym("target", 3)
        times = np.linspace(0, self.duration, K + 1)
        floor = self.clearance * 4 * times * (self.duration - times) / self.duration**2
        if self.terrain is None:  # the plane: the floor rises from the lower of start and target
            params = ca.vertcat(start, target, node)
            ground = [ca.fmin(start[2], target[2])] * (K + 1)
            nodes = [node] * (2 * K + 1)
        else:  # the relief under the straight line, sampled by `solve`; the node moves to where it rests at landing
            relief, node_end = ca.SX.sym("relief", K + 1), ca.SX.sym("node_end", 3)
            slack = ca.SX.sym("slack_allowance")  # 0: the tether kept taut (the node moves); SLACK_FREE: any
            params = ca.vertcat(start, target, node, relief, node_end, slack)
            ground = [relief[k] for k in range(K + 1)]
            taut_squared = (self.constants.tether_rest_length - TETHER_SMOOTHING_M) ** 2
            # The payload follows as the hop's tether tightens: a smoothstep from the node now to the node at
            # landing, at every collocation point (interval ends and midpoints).
            fractions = np.linspace(0.0, 1.0, 2 * K + 1)
            nodes = [node + float(3 * f**2 - 2 * f**3) * (node_end - node) for f in fractions]
        states = [ca.SX.sym(f"x{k}", 6) for k in range(K + 1)]
        thrusts = [ca.SX.sym(f"T{k}", 3) for k in range(K)]
        ends = [ca.SX.sym(f"v{k}", 6) for k in range(K)]
        decision, constraints, lower, upper, path_counts = [], [], [], [], []

        def add(expression: ca.SX, low: float, high: float) -> int:
            constraints.append(expression)
            lower.extend([low] * expression.shape[0])
            upper.extend([high] * expression.shape[0])
            return expression.shape[0]

        # fatrop needs each stage's dynamics explicit (x_{k+1} = v_k, the implicit Hermite-Simpson step on
        # v_k a path constraint); IPOPT alone gets the compact form, 6K variables and equalities fewer.
        stagewise = self.solver == "fatrop"
        for k in range(K):
            decision += [states[k], thrusts[k], ends[k]] if stagewise else [states[k], thrusts[k]]
            if stagewise:
                add(states[k + 1] - ends[k], 0, 0)  # the stage's dynamics, first (what fatrop expects)
            left, right = states[k], ends[k] if stagewise else states[k + 1]
            node_left, node_middle, node_right = nodes[2 * k], nodes[2 * k + 1], nodes[2 * k + 2]
            f_left, f_right = ode(left, thrusts[k], node_left), ode(right, thrusts[k], node_right)
            middle = 0.5 * (left + right) + h / 8 * (f_left - f_right)
            count = add(right - left - h / 6 * (f_left + 4 * ode(middle, thrusts[k], node_middle) + f_right), 0, 0)
            if k == 0:
                count += add(states[0] - ca.vertcat(start, 0, 0, 0), 0, 0)
            else:
                count += add(states[k][2] - floor[k] - ground[k], 0, np.inf)
                if self.terrain is not None and self.tether:  # the payload is dragged only along a taut tether
                    count += add(ca.sumsqr(states[k][:3] - nodes[2 * k]) - taut_squared + slack, 0, np.inf)
            # Scaled thrust bound (|T/T_max|^2 <= 1): tens of iterations when active, not hundreds.
            count += add(ca.sumsqr(thrusts[k] / self.thrust_max), -np.inf, 1)
            path_counts.append(count)
        decision.append(states[K])
        path_counts.append(add(states[K] - ca.vertcat(target, 0, 0, 0), 0, 0))
        objective = sum(ca.sumsqr(t) for t in thrusts) * h
        nlp = {"x": ca.vertcat(*decision), "p": params, "f": objective, "g": ca.vertcat(*constraints)}
        lbg, ubg = np.array(lower, dtype=float), np.array(upper, dtype=float)
        equality = [bool(low == high) for low, high in zip(lower, upper, strict=True)]
        options = {"print_time": False, "equality": equality,
                   "fatrop": {"print_level": 0, "tol": 1e-7, "max_iter": MAX_ITERATIONS},
                   "structure_detection": "manual",
                   "N": K, "nx": [6] * (K + 1), "nu": [9] * K + [0], "ng": path_counts}
        solvers = _Solvers(nlp, lbg, ubg, times, options)
        if self.solver == "fatrop":
            source = nlp if native_library is None else str(native_library)
            solvers.fatrop = ca.nlpsol("hop", "fatrop", source, options)
            solvers.native = native_library is not None
        return solvers

    def relief_along(self, start: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The believed relief d at the K+1 points of the straight line from start to target (the NLP's floor);
        HopInfeasible when the line leaves the terrain's map."""
        fractions = self._times / self.duration
        xy = start[None, :2] + fractions[:, None] * (target - start)[None, :2]
        relief = np.asarray(self.terrain.height(xy[:, 0], xy[:, 1]), dtype=float)
        if not np.isfinite(relief).all():
            raise HopInfeasible(f"hop from {np.round(start, 3).tolist()} to {np.round(target, 3).tolist()}: "
                                "the line leaves the terrain's map (or crosses cells with no data)")
        return relief

    def landing_hold_need(self, target: np.ndarray, node: np.ndarray) -> tuple[float, float]:
        """(thrust needed to hold at the target, tether tension there): the eq. 2 pull of the tether to `node`
        at rest plus the robot's weight, along the surface (the normal part the rock takes)."""
        c = self.constants
        force, tension = _resting_tether(c)(target, node)
        pull = np.asarray(force).ravel() * float(self.tether) + c.robot_mass * c.gravity_vector
        normal = np.array([0.0, 0.0, 1.0]) if self.terrain is None else \
            np.asarray(self.terrain.surface_normal(target[0], target[1]), dtype=float).ravel()
        along = pull - np.dot(pull, normal) * normal
        return float(np.linalg.norm(along)), float(tension) * float(self.tether)

    def check_landing_hold(self, target: np.ndarray, node: np.ndarray) -> None:
        """HopInfeasible (the reason named) when the thrust cannot hold the robot at the target while it grips."""
        need, tension = self.landing_hold_need(target, node)
        if need > self.thrust_max:
            raise HopInfeasible(
                f"landing at {np.round(target[:2], 3).tolist()} cannot be held: the tether pulls {tension:.2f} N "
                f"there, and with the weight along the surface holding needs {need:.2f} N > |T|max = "
                f"{self.thrust_max:g} N")

    def _initial_guess(self, start: np.ndarray, target: np.ndarray, relief: np.ndarray | None = None) -> np.ndarray:
        fractions = self._times / self.duration
        path = start[None, :] + fractions[:, None] * (target - start)[None, :]
        if relief is not None:  # over the ground, not through it
            path[:, 2] = np.maximum(path[:, 2], relief)
        path[:, 2] += self.clearance * 4 * fractions * (1 - fractions)
        velocity = np.gradient(path, self._times, axis=0)
        states = np.hstack([path, velocity])
        hover = -self.constants.robot_mass * self.constants.gravity_vector
        parts = [states[:-1], np.tile(hover, (self.intervals, 1))] + ([states[1:]] if self.solver == "fatrop" else [])
        return np.concatenate([np.hstack(parts).reshape(-1), states[-1]])

    def _shifted_previous(self, start: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The previous hop moved so it starts and ends where this one must (a warm start)."""
        K, size = self.intervals, STAGE_SIZE[self.solver]
        guess = self._previous["x"].copy()
        stages = guess[: size * K].reshape(K, size)
        old_start, old_target = stages[0, :3].copy(), guess[size * K:size * K + 3].copy()
        fractions = (self._times / self.duration)[:, None]
        shift = (1 - fractions) * (start - old_start) + fractions * (target - old_target)
        stages[:, 0:3] += shift[:-1]
        if size == STAGE_SIZE["fatrop"]:
            stages[:, 9:12] += shift[1:]
        guess[size * K:size * K + 3] += shift[-1]
        return guess

    def held_pulls(self, target: np.ndarray, node: np.ndarray, landing_node: np.ndarray) -> tuple[float, float]:
        """(tether tension at the target with the payload not moved, with it at the landing's rest), at rest."""
        tether = _resting_tether(self.constants)
        return float(tether(target, node)[1]) * self.tether, float(tether(target, landing_node)[1]) * self.tether

    def drags_payload(self, target: np.ndarray, node: np.ndarray, landing_node: np.ndarray) -> bool:
        """Whether the hop drags the payload: its tether at the target, the payload not moved, would pull more
        than DRAG_TOLERANCE_N harder than at the landing's rest."""
        held, landed = self.held_pulls(target, node, landing_node)
        return held > landed + DRAG_TOLERANCE_N

    def node_models(self, target: np.ndarray, node: np.ndarray, landing_node: np.ndarray,
                    retry: bool = False) -> list[str]:
        """The node models a terrain hop tries, in turn: "held" where it is (the paper's; a slack tether may
        swing), "dragged" to where it rests at landing along a tether kept taut, "landed" (already at its
        landing place, slack allowed). A hop that drags the payload (`drags_payload`) tries "held" last when it
        retries a landing whose grip failed (held, such a hop can be a slingshot: a run-up on a slack tether
        against a pull that never comes, docs/terrain_flights.md), or when the held tether would pull more than
        HELD_PULL_LIMIT x |T|max at the target (where the held NLP mostly fails, at a cost)."""
        if np.array_equal(landing_node, node):
            return ["held"]
        held, landed = self.held_pulls(target, node, landing_node)
        if held > landed + DRAG_TOLERANCE_N and (retry or held > HELD_PULL_LIMIT * self.thrust_max):
            return ["dragged", "landed", "held"]
        return ["held", "dragged", "landed"]

    def _terrain_parameter_sets(self, start: np.ndarray, target: np.ndarray, node: np.ndarray,
                                landing_node: np.ndarray, relief: np.ndarray,
                                retry: bool) -> list[tuple[str, str, np.ndarray]]:
        """(node model, floor, the NLP's parameters) to try in turn over a terrain: each node model with the
        paper's floor then the gentle one (folded into the relief: the NLP's floor is the paper's parabola over
        the relief parameters)."""
        free = self._slack_free
        nodes = {"held": (node, node, free), "dragged": (node, landing_node, 0.0),
                 "landed": (landing_node, landing_node, free)}
        fractions = self._times / self.duration
        gentle = relief + self.clearance * (gentle_floor(fractions) - 4 * fractions * (1 - fractions))
        return [(model, floor, np.concatenate([start, target, nodes[model][0], ground, nodes[model][1],
                                               [nodes[model][2]]]))
                for model in self.node_models(target, node, landing_node, retry)
                for floor, ground in (("paper", relief), ("gentle", gentle))]

    def _first_success(self, parameter_sets: list[tuple[str, str, np.ndarray]],
                       attempts: list) -> tuple[dict, dict, str, tuple[str, str]]:
        """(result, stats, solver name, (node model, floor)) of the first solve that succeeds (or of the last).

        Every parameter set with the first solver, then with the next. On the crater traverse fatrop solved 138
        of its 141 hops in 0.01 s each, while IPOPT after a failed fatrop failed too 28 times in 31, each at its
        iteration limit (0.2 s, 60% of the run's hop solving): set by set, a hop whose node must move (the
        third set) paid two of those first."""
        for name, solver_of, arguments in attempts:
            for model, floor, params in parameter_sets:
                solver = solver_of()
                result = solver(p=params, lbg=self._lbg, ubg=self._ubg, **arguments)
                stats = solver.stats()
                if stats["success"]:
                    return result, stats, name, (model, floor)
        return result, stats, name, (model, floor)

    def solve(self, start: ArrayLike, target: ArrayLike, node: ArrayLike, warm: bool = True,
              landing_node: ArrayLike | None = None, retry: bool = False) -> HopPlan:
        """The minimum-effort hop from `start` to `target` with the tether to `node` (all 3-vectors).
        The landing's hold is checked against the tether to `landing_node` (default `node`): where the node
        will be at touchdown if the payload moves meanwhile. `retry`: this landing's grip failed before
        (`node_models`).

        fatrop always starts from the straight-line guess: from it, it was faster over a whole climb
        than warm-started (whose worst cases took 40 iterations) and found hops of less effort (warm
        starts settle in the local minimum next to the previous hop). `warm` applies to IPOPT only.
        """
        start, target, node = (_position(name, value) for name, value in
                               (("start", start), ("target", target), ("node", node)))
        relief = None if self.terrain is None else self.relief_along(start, target)
        surface = 0.0 if relief is None else relief[-1]
        if target[2] < surface - TARGET_DEPTH_TOLERANCE_M:
            raise HopInputError(f"target = {target.tolist()}: z is {surface - target[2]:g} m below the surface "
                                f"(at most {TARGET_DEPTH_TOLERANCE_M:g} m allowed)")
        landing_node = node if landing_node is None else _position("landing_node", landing_node)
        self.check_landing_hold(target, landing_node)
        parameter_sets = [("held", "paper", np.concatenate([start, target, node]))] if relief is None else \
            self._terrain_parameter_sets(start, target, node, landing_node, relief, retry)
        solvers = self._solvers
        guess = {"x0": self._initial_guess(start, target, relief)}
        if self.solver == "fatrop":
            attempts = [("fatrop", lambda: solvers.fatrop, guess), ("ipopt", lambda: solvers.ipopt(False), guess)]
        else:
            attempts = [("ipopt", lambda: solvers.ipopt(False), guess)]
            if warm and self._previous is not None:
                attempts.insert(0, ("ipopt", lambda: solvers.ipopt(True), {
                    "x0": self._shifted_previous(start, target), "lam_g0": self._previous["lam_g"],
                    "lam_x0": self._previous["lam_x"]}))
        began = time.perf_counter()
        result, stats, used, (node_model, floor) = self._first_success(parameter_sets, attempts)
        elapsed = time.perf_counter() - began
        if not stats["success"]:
            self._previous = None
            raise HopInfeasible(
                f"hop from {np.round(start, 3).tolist()} to {np.round(target, 3).tolist()} in "
                f"{self.duration:g} s with |T| <= {self.thrust_max:g} N: IPOPT says {stats['return_status']}")
        solution = np.asarray(result["x"]).ravel()
        self._previous = {"x": solution, "lam_g": np.asarray(result["lam_g"]).ravel(),
                          "lam_x": np.asarray(result["lam_x"]).ravel()}
        K, size = self.intervals, STAGE_SIZE[self.solver]
        stages = solution[: size * K].reshape(K, size)
        states = np.vstack([stages[:, 0:6], solution[size * K:]])
        thrust = stages[:, 6:9].copy()
        peak = float(np.max(np.linalg.norm(thrust, axis=1)))
        if peak > self.thrust_max * (1 + 1e-6):
            raise HopInfeasible(f"hop solution needs {peak:.3f} N, above |T|max = {self.thrust_max:g} N")
        return HopPlan(times=self._times.copy(), states=states, thrust=thrust, effort=float(result["f"]),
                       iterations=int(stats["iter_count"]), solve_time_s=elapsed, solver=used,
                       node_model=node_model, floor=floor)


@lru_cache(maxsize=8)
def _resting_tether(constants: PhysicalConstants) -> ca.Function:
    """(robot position, node) -> (force on the robot, tension) of eq. 2 at rest, the exact law with these
    constants: built once, a call costs microseconds where evaluating the expression on numbers cost 0.4 ms."""
    robot, node = ca.SX.sym("robot", 3), ca.SX.sym("node", 3)
    c = {name: float(value) for name, value in zip(CONSTANT_NAMES, constants.as_vector(), strict=True)}
    force, tension = tether_tension(robot, ca.SX.zeros(3), node, ca.SX.zeros(3), c)
    return ca.Function("resting_tether", [robot, node], [force, tension])


def _position(name: str, value) -> np.ndarray:
    """`value` as a finite 3-vector, or a HopInputError naming it (a few numpy calls: solve's hot path)."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise HopInputError(f"{name} = {value!r}: must be a 3-vector of numbers") from None
    if array.shape != (3,):
        raise HopInputError(f"{name} = {value!r}: must be a 3-vector (x, y, z), not shape {array.shape}")
    if not np.isfinite(array).all():
        raise HopInputError(f"{name} = {array.tolist()}: must be finite")
    return array


def wait_for_native(timeout_s: float = 120.0) -> bool:
    """Wait until every background build of this process has ended; True if all went native.

    For benchmarks (time the warm-cache case) and for tests: a cold cache costs about 15 s of
    compilation per problem structure, during which hops are solved interpreted."""
    deadline = time.monotonic() + timeout_s
    for solvers in list(_SOLVERS.values()):
        for builder in (solvers.builder, solvers.fallback_builder):
            if builder is not None:
                builder.join(max(0.0, deadline - time.monotonic()))
    return all(solvers.native for solvers in _SOLVERS.values() if solvers.builder is not None)


def _go_native(solvers: _Solvers, solver: str) -> None:
    """Build (or load from the cache) the chosen solver's native NLP and swap it in; on any failure stay
    interpreted. fatrop cannot detect the stages of compiled functions: its options give the dimensions."""
    try:
        if solver == "fatrop":
            interpreted = solvers.fatrop
            library = shared_library("hop_nlp_fatrop", lambda path: _write_nlp_source(interpreted, path),
                                     optimisation="-O1", recipe=f"{solvers.recipe}_fatrop")
            if library is None:
                return
            solvers.fatrop = ca.nlpsol("hop", "fatrop", str(library), solvers.fatrop_options)
            solvers.native = True
        else:
            solvers.native = _ipopt_native(solvers)
    except Exception:  # noqa: BLE001 - a failed build only costs speed
        return


def _ipopt_native(solvers: _Solvers) -> bool:
    """IPOPT's pair (cold, warm) on the native NLP, swapped in; False (interpreted kept) when it cannot be built."""
    try:
        interpreted = solvers.ipopt(False)
        library = shared_library("hop_nlp_ipopt", lambda path: _write_nlp_source(interpreted, path),
                                 optimisation="-O1", recipe=f"{solvers.recipe}_ipopt")
        if library is None:
            return False
        cold = ca.nlpsol("hop_ipopt", "ipopt", str(library), IPOPT_OPTIONS)
        warm = ca.nlpsol("hop_ipopt_warm", "ipopt", str(library), IPOPT_WARM_OPTIONS)
        with solvers.lock:
            solvers.ipopt_cold, solvers.ipopt_warm = cold, warm
        return True
    except Exception:  # noqa: BLE001 - a failed build only costs speed
        return False


def _write_nlp_source(solver: ca.Function, path: Path) -> None:
    """C source of the solver's NLP functions (objective, constraints and their derivatives).

    Written with a CodeGenerator into `path`'s folder: `generate_dependencies` would write into the
    process's working directory, and changing that from a background thread is not safe.
    """
    generator = ca.CodeGenerator(path.name, {"with_header": False})
    generator.add(solver.oracle())
    for name in ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l"):
        generator.add(solver.get_function(name))
    generator.generate(str(path.parent) + os.sep)


def analytic_minimum_effort(distance: float, duration: float, gravity: float, mass: float = 1.0) -> float:
    """Closed-form integral of |T|^2 for a free point mass moved rest-to-rest over `distance`.

    With a = T/m + f_g and |T|^2 minimised, a(t) is linear: 12 d^2 / tau^3 + g^2 tau per unit mass squared.
    """
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration = {duration!r}: must be a finite number of seconds > 0")
    return mass**2 * (12 * distance**2 / duration**3 + gravity**2 * duration)
