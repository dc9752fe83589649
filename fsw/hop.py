"""Hop trajectory optimization, the paper's eq. 9, with CasADi and IPOPT.

    min  integral of |T|^2 dt
    s.t. m_r r'' = f_t(r, r') + m_r f_g + T     (the robot released, its tether to a fixed node)
         r(0) = r_0, r(tau) = r_tau, r'(0) = r'(tau) = 0,  |T| <= T_max,
         z(t) >= clearance * 4 t (tau - t) / tau^2   (so the hop leaves the ground)

The tether force is `sim_hil.model.tether_tension`, the same expression the plant integrates;
the payload is held still by the gripped robots during a hop, so the node is fixed. Direct
collocation (Hermite-Simpson) with piecewise-constant thrust. The solver is built once per
(intervals, tau) and reused for every hop, warm-started from the previous solution.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from sim_hil.compiled import shared_library
from sim_hil.model import CONSTANT_NAMES, PhysicalConstants, gravity_vector, tether_tension

# Rounding of the tether's slack/taut switch for IPOPT (metres of stretch); the plant is exact.
TETHER_SMOOTHING_M = 0.005


class HopInfeasible(RuntimeError):
    """No hop satisfies eq. 9's constraints; the message says which and why."""


@dataclass(frozen=True)
class HopPlan:
    """A solved hop: times (K+1), states (K+1 x 6: r, v), thrust (K x 3, newtons)."""

    times: np.ndarray
    states: np.ndarray
    thrust: np.ndarray
    effort: float            # integral of |T|^2 dt, N^2 s
    iterations: int
    solve_time_s: float

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, thrust) at time t into the hop: states interpolated, thrust held."""
        t = min(max(t, 0.0), self.duration)
        step = self.times[1] - self.times[0]
        k = min(int(t / step), len(self.thrust) - 1)
        fraction = (t - self.times[k]) / step
        state = (1 - fraction) * self.states[k] + fraction * self.states[k + 1]
        return state[:3], state[3:], self.thrust[k]


@dataclass
class _Solvers:
    """One problem structure's solvers, shared by every robot of a team in this process.

    The interpreted solvers are ready at once; native ones replace them when a background build
    finishes (IPOPT spends most of a hop evaluating the Hessian, which native code does faster).
    """

    cold: ca.Function
    warm: ca.Function
    lbg: np.ndarray
    ubg: np.ndarray
    times: np.ndarray
    cold_options: dict
    warm_options: dict
    native: bool = False


_SOLVERS: dict[tuple, _Solvers] = {}
_SOLVERS_LOCK = threading.Lock()


class HopOptimizer:
    """Eq. 9 for one robot; build once, call `solve` for every hop."""

    def __init__(self, constants: PhysicalConstants, thrust_max: float, duration: float, intervals: int = 30,
                 clearance: float = 0.1, tether: bool = True, native: bool = True):
        """`native`: build the NLP as native code in the background (cached per machine) and switch to it."""
        self.constants, self.thrust_max, self.duration = constants, thrust_max, duration
        self.intervals, self.clearance, self.tether = intervals, clearance, tether
        self._previous: dict[str, np.ndarray] | None = None
        # Robots of one team share the same problem structure: build its solvers once per process.
        key = (constants, thrust_max, duration, intervals, clearance, tether)
        with _SOLVERS_LOCK:
            if key not in _SOLVERS:
                _SOLVERS[key] = self._build()
                if native:
                    threading.Thread(target=_go_native, args=(_SOLVERS[key],), daemon=True,
                                     name="hop-nlp-build").start()
        self._solvers = _SOLVERS[key]
        self._lbg, self._ubg, self._times = self._solvers.lbg, self._solvers.ubg, self._solvers.times

    def _build(self) -> _Solvers:
        # The constants are folded in as numbers: the Hessian IPOPT evaluates is several times smaller.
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
        # but no chain of nested stages, so IPOPT's Hessian stays a few thousand operations.
        h = self.duration / self.intervals
        left, right = ca.SX.sym("left", 6), ca.SX.sym("right", 6)
        f_left, f_right = ode(left, thrust, node), ode(right, thrust, node)
        middle = 0.5 * (left + right) + h / 8 * (f_left - f_right)
        defect = right - left - h / 6 * (f_left + 4 * ode(middle, thrust, node) + f_right)
        collocation = ca.Function("collocation", [left, right, thrust, node], [defect])

        K = self.intervals
        states = ca.SX.sym("X", 6, K + 1)
        thrusts = ca.SX.sym("U", 3, K)
        start, target = ca.SX.sym("start", 3), ca.SX.sym("target", 3)
        params = ca.vertcat(start, target, node)
        dt = self.duration / K
        defects = collocation.map(K)(states[:, :K], states[:, 1:], thrusts, ca.repmat(node, 1, K))
        constraints = [ca.vec(defects),
                       states[:, 0] - ca.vertcat(start, 0, 0, 0),
                       states[:, K] - ca.vertcat(target, 0, 0, 0)]
        # Scaled thrust bound (|T/T_max|^2 <= 1): IPOPT converges in tens of iterations, not hundreds.
        bound = ca.sum1((thrusts / self.thrust_max) ** 2).T
        times = np.linspace(0, self.duration, K + 1)
        floor = self.clearance * 4 * times * (self.duration - times) / self.duration**2
        height = states[2, 1:K].T - floor[1:K] - ca.fmin(start[2], target[2])
        constraints += [bound, height]
        objective = ca.sumsqr(thrusts) * dt
        decision = ca.vertcat(ca.vec(states), ca.vec(thrusts))
        nlp = {"x": decision, "p": params, "f": objective, "g": ca.vertcat(*constraints)}
        options = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-7,
                   "ipopt.max_iter": 300, "ipopt.mu_strategy": "adaptive"}
        warm_options = {**options, "ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-9,
                        "ipopt.warm_start_mult_bound_push": 1e-9, "ipopt.mu_init": 1e-5}
        solver = ca.nlpsol("hop", "ipopt", nlp, options)
        warm_solver = ca.nlpsol("hop_warm", "ipopt", nlp, warm_options)
        n_equalities, n_bound, n_height = 6 * K + 12, K, K - 1
        lbg = np.concatenate([np.zeros(n_equalities), np.full(n_bound, -np.inf), np.zeros(n_height)])
        ubg = np.concatenate([np.zeros(n_equalities), np.ones(n_bound), np.full(n_height, np.inf)])
        return _Solvers(solver, warm_solver, lbg, ubg, times, options, warm_options)

    def _initial_guess(self, start: np.ndarray, target: np.ndarray) -> np.ndarray:
        fractions = self._times / self.duration
        path = start[None, :] + fractions[:, None] * (target - start)[None, :]
        path[:, 2] += self.clearance * 4 * fractions * (1 - fractions)
        velocity = np.gradient(path, self._times, axis=0)
        states = np.hstack([path, velocity])
        hover = -self.constants.robot_mass * self.constants.gravity_vector
        thrust = np.tile(hover, (self.intervals, 1))
        return np.concatenate([states.reshape(-1), thrust.reshape(-1)])

    def solve(self, start, target, node, warm: bool = True) -> HopPlan:
        """The minimum-effort hop from `start` to `target` with the tether to `node` (all 3-vectors)."""
        import time

        start, target, node = (np.asarray(a, dtype=float) for a in (start, target, node))
        params = np.concatenate([start, target, node])
        K = self.intervals
        use_warm = warm and self._previous is not None
        if use_warm:
            guess = self._previous["x"].copy()
            # Shift the previous hop so it starts and ends where this one must.
            shape = guess[: 6 * (K + 1)].reshape(K + 1, 6)
            old_start, old_target = shape[0, :3].copy(), shape[-1, :3].copy()
            fractions = (self._times / self.duration)[:, None]
            shape[:, :3] += (1 - fractions) * (start - old_start) + fractions * (target - old_target)
            arguments = {"x0": guess, "lam_g0": self._previous["lam_g"], "lam_x0": self._previous["lam_x"]}
            solver = self._solvers.warm
        else:
            arguments = {"x0": self._initial_guess(start, target)}
            solver = self._solvers.cold
        began = time.perf_counter()
        result = solver(p=params, lbg=self._lbg, ubg=self._ubg, **arguments)
        elapsed = time.perf_counter() - began
        stats = solver.stats()
        if not stats["success"] and use_warm:
            return self.solve(start, target, node, warm=False)
        if not stats["success"]:
            self._previous = None
            raise HopInfeasible(
                f"hop from {np.round(start, 3).tolist()} to {np.round(target, 3).tolist()} in "
                f"{self.duration:g} s with |T| <= {self.thrust_max:g} N: IPOPT says {stats['return_status']}")
        solution = np.asarray(result["x"]).ravel()
        self._previous = {"x": solution, "lam_g": np.asarray(result["lam_g"]).ravel(),
                          "lam_x": np.asarray(result["lam_x"]).ravel()}
        states = solution[: 6 * (K + 1)].reshape(K + 1, 6)
        thrust = solution[6 * (K + 1):].reshape(K, 3)
        peak = float(np.max(np.linalg.norm(thrust, axis=1)))
        if peak > self.thrust_max * (1 + 1e-6):
            raise HopInfeasible(f"hop solution needs {peak:.3f} N, above |T|max = {self.thrust_max:g} N")
        return HopPlan(times=self._times.copy(), states=states, thrust=thrust, effort=float(result["f"]),
                       iterations=int(stats["iter_count"]), solve_time_s=elapsed)


def _go_native(solvers: _Solvers) -> None:
    """Build (or load from the cache) the native NLP and swap it in; on any failure stay interpreted."""
    try:
        library = shared_library("hop_nlp", lambda path: _write_nlp_source(solvers.cold, path), optimisation="-O1")
        if library is None:
            return
        cold = ca.nlpsol("hop", "ipopt", str(library), solvers.cold_options)
        warm = ca.nlpsol("hop_warm", "ipopt", str(library), solvers.warm_options)
        solvers.cold, solvers.warm, solvers.native = cold, warm, True  # plain attribute swaps
    except Exception:  # noqa: BLE001 - a failed build only costs speed
        return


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
    return mass**2 * (12 * distance**2 / duration**3 + gravity**2 * duration)
