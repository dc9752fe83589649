"""Configuration design by NSGA-II (paper section VII, eq. 10 and 11), with pymoo.

The genotype is the paper's m = 360 / alpha bits (see `craterhaul.app.config_fitness`). pymoo minimises, so
the objectives it sees are F = [-f1, f2, f3]; the constraints (pymoo's G <= 0, handled by NSGA-II's
constrained domination) are
  g1 tether-crossing pair seconds (eq. 10's l_i cap l_j = empty),
  g2 1 - robot count (a team needs a robot), g3 robot count - optimizer.max_robots.
Each generation's whole offspring population is one `_evaluate` call, simulated in batches.
Genotypes already simulated are not simulated again (the fitness climb is deterministic).

Eq. 11 ranks the final front: every objective normalised to [0, 1] with fixed scales (so fitness
is comparable across generations, as in the paper's Fig. 8), larger is better:
  n1 = clip(f1 / |R_goal - R_0|, 0, 1), n2 = 1 - clip(f2 / angle_scale, 0, 1), n3 likewise for f3;
  fitness = alpha_1 n1 + alpha_2 n2 + alpha_3 n3.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.core.callback import Callback
from pymoo.core.problem import Problem
from pymoo.core.sampling import Sampling
from pymoo.operators.crossover.pntx import TwoPointCrossover
from pymoo.operators.mutation.bitflip import BitflipMutation
from pymoo.operators.sampling.rnd import BinaryRandomSampling
from pymoo.optimize import minimize

from craterhaul.app.config_fitness import ClimbScores, ConfigurationFitness, genotype_angles, node_count
from craterhaul.profile import Profile, ProfileError


def check_node_angle(profile: Profile) -> int:
    """m for the profile's alpha, or a ProfileError naming the key."""
    alpha = profile.optimizer.node_angle_deg
    try:
        return node_count(alpha)
    except ValueError:
        raise ProfileError(f"optimizer.node_angle_deg = {alpha!r}: must divide 360 into whole nodes") from None


def normalised_objectives(distance_m: np.ndarray, theta_max_deg: np.ndarray, theta_mean_deg: np.ndarray,
                          climb_length_m: float, angle_scale_deg: float) -> np.ndarray:
    """(P x 3) objectives on [0, 1], larger better (see the module docstring)."""
    return np.column_stack([np.clip(np.asarray(distance_m) / climb_length_m, 0.0, 1.0),
                            1.0 - np.clip(np.asarray(theta_max_deg) / angle_scale_deg, 0.0, 1.0),
                            1.0 - np.clip(np.asarray(theta_mean_deg) / angle_scale_deg, 0.0, 1.0)])


def weighted_fitness(normalised: np.ndarray, weights: list[float] | np.ndarray) -> np.ndarray:
    """Eq. 11: alpha_1 n1 + alpha_2 n2 + alpha_3 n3."""
    return np.asarray(normalised) @ np.asarray(weights, dtype=float)


class RobotCountSampling(Sampling):
    """Initial genotypes whose robot count is uniform in 1..max_robots, on nodes drawn at random.

    Every bit at 50% (pymoo's BinaryRandomSampling) puts nearly every team between m/2 - 2 sqrt(m)
    and m/2 + 2 sqrt(m) robots, so small teams (the paper's three) would never be in generation 0.
    """

    def __init__(self, max_robots: int):
        super().__init__()
        self.max_robots = max_robots

    def _do(self, problem, n_samples, *args, random_state=None, **kwargs):
        bits = problem.n_var
        top = min(bits, self.max_robots)
        genotypes = np.zeros((n_samples, bits), dtype=bool)
        for row, count in zip(genotypes, random_state.integers(1, top + 1, size=n_samples), strict=True):
            row[random_state.choice(bits, size=count, replace=False)] = True
        return genotypes


class ConfigurationProblem(Problem):
    """Eq. 10 as a pymoo problem over the batch of a whole population; results cached per genotype."""

    def __init__(self, evaluate: Callable[[np.ndarray], ClimbScores], bits: int, max_robots: int):
        super().__init__(n_var=bits, n_obj=3, n_ieq_constr=3, xl=0, xu=1, vtype=bool)
        self._evaluate_batch = evaluate
        self.max_robots = max_robots
        self.cache: dict[bytes, np.ndarray] = {}
        self.simulated = 0

    @staticmethod
    def key(genotype: np.ndarray) -> bytes:
        return np.packbits(np.asarray(genotype, dtype=bool)).tobytes()

    def scores(self, genotypes: np.ndarray) -> np.ndarray:
        """(P x 8) rows of ClimbScores fields for these genotypes, simulating only the new ones."""
        genotypes = np.asarray(genotypes, dtype=bool)
        keys = [self.key(g) for g in genotypes]
        fresh = {}
        for key, genotype in zip(keys, genotypes, strict=True):
            if key not in self.cache and key not in fresh:
                fresh[key] = genotype
        if fresh:
            result = self._evaluate_batch(np.array(list(fresh.values())))
            rows = np.column_stack([getattr(result, name) for name in ClimbScores.__dataclass_fields__])
            self.cache.update(zip(fresh, rows, strict=True))
            self.simulated += len(fresh)
        return np.array([self.cache[key] for key in keys])

    def _evaluate(self, x, out, *args, **kwargs):
        rows = self.scores(x)
        counts = np.asarray(x, dtype=bool).sum(axis=1)
        out["F"] = np.column_stack([-rows[:, 0], rows[:, 1], rows[:, 2]])
        out["G"] = np.column_stack([rows[:, 3], 1.0 - counts, counts - self.max_robots])


@dataclass
class GenerationRecord:
    generation: int
    evaluations: int
    fitness: np.ndarray          # eq. 11 of every individual of the population after survival
    feasible: np.ndarray
    front_size: int
    elapsed_s: float


@dataclass
class OptimizationResult:
    genotypes: np.ndarray        # the final feasible non-dominated front (K x m)
    objectives: np.ndarray       # (K x 3): f1 distance m, f2 theta_max deg, f3 theta_mean deg
    scores: np.ndarray           # (K x 8): every ClimbScores field
    normalised: np.ndarray       # (K x 3)
    fitness: np.ndarray          # (K,) eq. 11
    best: int                    # index of the fittest front member
    history: list[GenerationRecord] = field(default_factory=list)
    evaluations: int = 0
    simulated: int = 0
    elapsed_s: float = 0.0
    seed: int = 0

    @property
    def best_genotype(self) -> np.ndarray:
        return self.genotypes[self.best]


class _Progress(Callback):
    def __init__(self, problem: ConfigurationProblem, rank: Callable[[np.ndarray], np.ndarray],
                 report: Callable[[GenerationRecord], None] | None, began: float):
        super().__init__()
        self.problem, self.rank, self.report, self.began = problem, rank, report, began
        self.records: list[GenerationRecord] = []

    def notify(self, algorithm):
        pop = algorithm.pop
        fitness = self.rank(pop.get("X"))
        feasible = pop.get("CV").ravel() <= 0
        front = algorithm.opt
        front_size = int(np.sum(front.get("CV").ravel() <= 0)) if front is not None else 0
        record = GenerationRecord(generation=int(algorithm.n_gen), evaluations=int(algorithm.evaluator.n_eval),
                                  fitness=fitness, feasible=feasible, front_size=front_size,
                                  elapsed_s=time.perf_counter() - self.began)
        self.records.append(record)
        if self.report is not None:
            self.report(record)


def build_algorithm(profile: Profile, bits: int) -> NSGA2:
    """NSGA-II with the profile's operators (see docs/optimizer.md for the probabilities)."""
    opt = profile.optimizer
    sampling = (RobotCountSampling(opt.max_robots) if opt.sampling == "uniform_count"
                else BinaryRandomSampling())
    bit_probability = opt.mutation_bit_probability or 1.0 / bits
    return NSGA2(pop_size=opt.population, sampling=sampling,
                 crossover=TwoPointCrossover(prob=opt.crossover_probability),
                 mutation=BitflipMutation(prob=opt.mutation_probability, prob_var=bit_probability),
                 eliminate_duplicates=True)


class ClusterConfigurationFitness(ConfigurationFitness):
    """The fitness climbs of a population on a Dask cluster's workers instead of a local process pool.

    The batches of one evaluation go out together through the client's concurrent.futures executor; the
    workers build or load the native climbs themselves (a climb pickles as the path of its shared object,
    so a machine of the cluster needs the same native cache directory, or builds its own)."""

    def __init__(self, profile: Profile, client, notice: Callable[[str], None] | None = None):
        super().__init__(profile, workers=1, notice=notice)
        from craterhaul.app.cluster import cluster_threads

        self.client = client
        # At least 2, so that every evaluation of more than one batch goes to the cluster.
        self.workers = max(2, cluster_threads(client))

    def _worker_pool(self):
        if self._pool is None:
            self._pool = self.client.get_executor(pure=False)
        return self._pool


def optimize_configuration(profile: Profile, report: Callable[[GenerationRecord], None] | None = None,
                           evaluate: Callable[[np.ndarray], ClimbScores] | None = None,
                           climb_length_m: float | None = None,
                           notice: Callable[[str], None] | None = None, client=None) -> OptimizationResult:
    """Run NSGA-II on the profile's climb. `evaluate` replaces the simulated climbs (tests, stand-ins);
    `notice` hears about long waits (the first run's native compiles); `client` (a `distributed.Client`)
    runs the climbs on its cluster instead of optimizer.workers local processes."""
    bits = check_node_angle(profile)
    opt = profile.optimizer
    seed = profile.mission.seed + opt.seed_offset
    began = time.perf_counter()
    fitness_model = None
    if evaluate is None:
        fitness_model = (ClusterConfigurationFitness(profile, client, notice=notice) if client is not None
                         else ConfigurationFitness(profile, notice=notice))
        evaluate = fitness_model.evaluate
        climb_length_m = fitness_model.settings.climb_length_m
    if climb_length_m is None:
        start, goal = np.asarray(profile.payload.start[:2]), np.asarray(profile.payload.goal[:2])
        climb_length_m = float(np.linalg.norm(goal - start))
    problem = ConfigurationProblem(evaluate, bits, opt.max_robots)

    def rank(genotypes: np.ndarray) -> np.ndarray:
        rows = problem.scores(genotypes)
        return weighted_fitness(normalised_objectives(rows[:, 0], rows[:, 1], rows[:, 2], climb_length_m,
                                                      opt.angle_scale_deg), opt.weights)

    progress = _Progress(problem, rank, report, began)
    try:
        result = minimize(problem, build_algorithm(profile, bits), ("n_gen", opt.generations), seed=seed,
                          callback=progress, verbose=False)
    finally:
        if fitness_model is not None:
            fitness_model.close()
    front = result.opt
    front = front[front.get("CV").ravel() <= 0] if front is not None else []
    if len(front) == 0:
        # No feasible configuration: report the least-violating individuals of the final population.
        pop = result.pop
        violation = pop.get("CV").ravel()
        front = pop[violation <= violation.min()]
    genotypes = np.asarray(front.get("X"), dtype=bool)
    order = np.lexsort(genotypes.T[::-1])  # a stable order for the files: by genotype
    genotypes = genotypes[order]
    rows = problem.scores(genotypes)
    normalised = normalised_objectives(rows[:, 0], rows[:, 1], rows[:, 2], climb_length_m, opt.angle_scale_deg)
    fitness = weighted_fitness(normalised, opt.weights)
    return OptimizationResult(genotypes=genotypes, objectives=rows[:, :3], scores=rows, normalised=normalised,
                              fitness=fitness, best=int(np.argmax(fitness)), history=progress.records,
                              evaluations=int(result.algorithm.evaluator.n_eval), simulated=problem.simulated,
                              elapsed_s=time.perf_counter() - began, seed=seed)


def configuration_profile(profile: Profile, genotype: np.ndarray) -> dict:
    """The profile as tables with the team replaced by this configuration (ready for `dump_toml`)."""
    from craterhaul.profile import profile_to_dict

    angles = genotype_angles(genotype, profile.optimizer.node_angle_deg)
    data = profile_to_dict(profile)
    data["robots"] = {**data["robots"], "count": len(angles), "attach_angles_deg": angles}
    data["mission"] = {**data["mission"], "name": f"{profile.mission.name}_optimized"}
    return data


def score_fields() -> list[str]:
    return list(ClimbScores.__dataclass_fields__)


__all__ = ["ClusterConfigurationFitness", "ConfigurationProblem", "OptimizationResult", "GenerationRecord",
           "RobotCountSampling", "build_algorithm", "check_node_angle", "configuration_profile",
           "normalised_objectives", "optimize_configuration", "score_fields", "weighted_fitness"]
