"""`craterhaul optimize PROFILE --out DIR`: NSGA-II configuration design (paper section VII, Fig. 8).

Writes DIR/pareto.json and DIR/pareto.csv (the final feasible front), DIR/best.toml (the profile
with the fittest team, ready for `craterhaul simulate`) and DIR/fitness.png (Fig. 8).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
from pathlib import Path

import numpy as np

from craterhaul.checks import SEED_MAX, check_flag_integer
from craterhaul.errors import UserError
from craterhaul.output import claim_output_dir, save_figure, table, write_atomically, write_json
from craterhaul.profile import Profile, ProfileError, dump_toml, load_profile, profile_from_dict, profile_to_dict


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML); its [optimizer] table configures the run")
    parser.add_argument("--out", required=True, help="directory for pareto.json/.csv, best.toml, fitness.png")
    parser.add_argument("--generations", type=int, default=None, help="override optimizer.generations")
    parser.add_argument("--population", type=int, default=None, help="override optimizer.population")
    parser.add_argument("--seed", type=int, default=None, help="override mission.seed (NSGA-II's seed base)")
    parser.add_argument("--workers", type=int, default=None, help="override optimizer.workers")
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                        help="run the fitness climbs on this Dask scheduler's workers (default: optimizer.workers "
                             "local processes)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def _overridden(profile: Profile, args: argparse.Namespace) -> Profile:
    optimizer, mission = profile.optimizer, profile.mission
    for flag, least in (("generations", 1), ("population", 4), ("workers", 1)):
        value = getattr(args, flag)
        if value is not None:
            if value < least:
                raise UserError(f"--{flag} {value}: must be >= {least}")
            optimizer = dataclasses.replace(optimizer, **{flag: value})
    check_flag_integer("--seed", args.seed, 0, SEED_MAX)  # named as the flag, not as mission.seed
    if args.seed is not None:
        mission = dataclasses.replace(mission, seed=args.seed)
    # Checked again as a whole, so a flag meets the same bounds as the profile's own value.
    overridden = dataclasses.replace(profile, optimizer=optimizer, mission=mission)
    try:
        return profile_from_dict(profile_to_dict(overridden), source=profile.source)
    except ProfileError as error:
        message = str(error)
        for flag in ("generations", "population", "workers"):
            value = getattr(args, flag)
            field = f"optimizer.{flag} = {value}: "
            if value is not None and message.startswith(field):  # name the flag the value came from
                raise UserError(f"--{flag} {value}: {message[len(field):]}") from None
        raise


def _bits(genotype: np.ndarray) -> str:
    return "".join("1" if b else "0" for b in genotype)


def _progress(args: argparse.Namespace, generations: int):
    """(report, notice) for the run: a line per generation with its ETA, and what a long wait is for, on
    stderr (the tables stay alone on stdout); nothing with --quiet."""
    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    last = {"elapsed_s": 0.0}

    def report(record) -> None:
        # What is left at the pace of the last generation (the first one's includes any compiling).
        remaining = (record.elapsed_s - last["elapsed_s"]) * (generations - record.generation)
        last["elapsed_s"] = record.elapsed_s
        say(f"{f'{record.generation}/{generations}':>7} {record.evaluations:6d} {record.fitness.max():7.3f} "
            f"{record.fitness.mean():7.3f} {record.front_size:6d} {record.elapsed_s:8.1f}s {remaining:6.0f}s")

    say(f"{'gen':>7} {'evals':>6} {'best':>7} {'mean':>7} {'front':>6} {'elapsed':>9} {'left':>7}")
    return report, say


def _front_entries(result, alpha: float) -> list[dict]:
    """The final front as pareto.json's entries."""
    from craterhaul.app.config_fitness import genotype_angles
    from craterhaul.app.optimizer import score_fields

    fields = score_fields()
    entries = []
    for k, genotype in enumerate(result.genotypes):
        scores = dict(zip(fields, (float(v) for v in result.scores[k]), strict=True))
        scores["reached_goal"] = bool(scores["reached_goal"])
        entries.append({"genotype": _bits(genotype), "robots": int(genotype.sum()),
                        "attach_angles_deg": genotype_angles(genotype, alpha),
                        "objectives": {"f1_distance_m": float(result.objectives[k, 0]),
                                       "f2_theta_max_deg": float(result.objectives[k, 1]),
                                       "f3_theta_mean_deg": float(result.objectives[k, 2])},
                        "normalised": [float(v) for v in result.normalised[k]],
                        "fitness": float(result.fitness[k]), "scores": scores, "best": k == result.best})
    return entries


def _write_files(out: Path, profile: Profile, result, entries: list[dict]) -> None:
    """pareto.json, pareto.csv, best.toml and fitness.png."""
    from craterhaul.app.optimizer import configuration_profile

    opt, alpha = profile.optimizer, profile.optimizer.node_angle_deg
    write_json(out / "pareto.json", {
        "profile": profile.mission.name, "source": profile.source, "seed": result.seed,
        "node_angle_deg": alpha, "population": opt.population, "generations": opt.generations,
        "crossover_probability": opt.crossover_probability, "mutation_probability": opt.mutation_probability,
        "mutation_bit_probability": opt.mutation_bit_probability or 1.0 / len(result.best_genotype),
        "weights": opt.weights, "fuel_budget_n_s": opt.fuel_budget_n_s, "time_limit_s": opt.time_limit_s,
        "evaluations": result.evaluations, "simulated": result.simulated, "elapsed_s": result.elapsed_s,
        "history": [{"generation": r.generation, "evaluations": r.evaluations, "best": float(r.fitness.max()),
                     "mean": float(r.fitness.mean()), "front_size": r.front_size, "elapsed_s": r.elapsed_s}
                    for r in result.history],
        "front": entries})
    header = "genotype,robots,attach_angles_deg,f1_distance_m,f2_theta_max_deg,f3_theta_mean_deg," \
             "fitness,fuel_n_s,crossing_pair_s,best"
    lines = [header] + [
        f"{e['genotype']},{e['robots']},{' '.join(f'{a:g}' for a in e['attach_angles_deg'])},"
        f"{e['objectives']['f1_distance_m']:.6f},{e['objectives']['f2_theta_max_deg']:.6f},"
        f"{e['objectives']['f3_theta_mean_deg']:.6f},{e['fitness']:.6f},{e['scores']['fuel_n_s']:.6f},"
        f"{e['scores']['crossing_pair_s']:.6f},{int(e['best'])}" for e in entries]
    write_atomically(out / "pareto.csv", "\n".join(lines) + "\n")
    comment = (f"# {profile.mission.name} with the fittest team of `craterhaul optimize` (seed {result.seed}, "
               f"{opt.generations} generations of {opt.population}): "
               f"eq. 11 fitness {result.fitness[result.best]:.4f}\n")
    write_atomically(out / "best.toml", comment + dump_toml(configuration_profile(profile, result.best_genotype)))
    plot_fitness(result, profile, out / "fitness.png")


def run(args: argparse.Namespace) -> int:
    profile = _overridden(load_profile(args.profile), args)  # every check before anything runs
    from craterhaul.app.optimizer import check_node_angle

    check_node_angle(profile)
    if args.scheduler is not None:
        from craterhaul.app.cluster import check_scheduler_address

        check_scheduler_address(args.scheduler)
        if args.workers is not None:
            raise UserError(f"--workers {args.workers}: not with --scheduler (its cluster has the workers it was "
                            "given)")
    with contextlib.ExitStack() as stack:
        client = None
        if args.scheduler is not None:  # connected before --out is made: a refused scheduler writes nothing
            from craterhaul.app.cluster import dask_client

            client = stack.enter_context(dask_client(args.scheduler))
        out = claim_output_dir(args.out, "optimize")  # an earlier run there is moved aside and said so
        from craterhaul.app.optimizer import optimize_configuration

        report, notice = _progress(args, profile.optimizer.generations)
        result = optimize_configuration(profile, report=report, notice=notice, client=client)
    entries = _front_entries(result, profile.optimizer.node_angle_deg)
    _write_files(out, profile, result, entries)
    rows = [(e["genotype"], e["robots"], " ".join(f"{a:g}" for a in e["attach_angles_deg"]),
             e["objectives"]["f1_distance_m"], e["objectives"]["f2_theta_max_deg"],
             e["objectives"]["f3_theta_mean_deg"], e["fitness"], "*" if e["best"] else "") for e in entries]
    print(table(["genotype", "N", "nodes (deg)", "f1 (m)", "f2 (deg)", "f3 (deg)", "fitness", "best"], rows))
    print(f"{result.evaluations} evaluations ({result.simulated} climbs simulated) in {result.elapsed_s:.1f} s")
    print(f"wrote {out / 'pareto.json'}, {out / 'pareto.csv'}, {out / 'best.toml'}, {out / 'fitness.png'}")
    return 0


def plot_fitness(result, profile: Profile, path: Path) -> None:
    """The paper's Fig. 8: every individual's eq. 11 fitness per generation, the mean, the fittest team."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from craterhaul.statics import node_positions_body

    figure, axes = plt.subplots(figsize=(8, 5))
    for record in result.history:
        x = np.full(len(record.fitness), record.generation)
        axes.scatter(x[record.feasible], record.fitness[record.feasible], s=10, color="tab:blue", alpha=0.5,
                     label="individual" if record.generation == 1 else None)
        if (~record.feasible).any():
            axes.scatter(x[~record.feasible], record.fitness[~record.feasible], s=14, marker="x",
                         color="tab:gray", label="infeasible" if record.generation == 1 else None)
    generations = [r.generation for r in result.history]
    axes.plot(generations, [r.fitness.mean() for r in result.history], color="tab:red", lw=2, label="mean")
    direction = "up" if profile.payload.goal[1] >= profile.payload.start[1] else "down"
    axes.set_title(f"{profile.mission.name}: NSGA-II fitness (eq. 11), climbing {direction}")
    axes.set_xlabel("generation")
    axes.set_ylabel("fitness")
    axes.set_xticks(generations[:: max(1, len(generations) // 10)])
    axes.grid(alpha=0.3)
    axes.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)  # outside: it hid generation 1
    # The fittest configuration, drawn in its formation, in the bottom-right corner (as in Fig. 8).
    inset = axes.inset_axes([0.68, 0.04, 0.3, 0.42])
    radius = profile.payload.radius_m
    angles = np.flatnonzero(result.best_genotype) * profile.optimizer.node_angle_deg
    nodes = node_positions_body(angles, radius)
    reach = radius + profile.tether.rest_length_m
    circle = np.linspace(0, 2 * np.pi, 100)
    inset.fill(radius * np.cos(circle), radius * np.sin(circle), color="0.85", ec="0.3")
    every = node_positions_body(np.arange(0, 360, profile.optimizer.node_angle_deg), radius)
    inset.scatter(every[:, 0], every[:, 1], s=4, color="0.5")
    for node in nodes:
        robot = node / radius * reach
        inset.plot([node[0], robot[0]], [node[1], robot[1]], color="k", lw=1)
        inset.scatter(*robot, s=40, color="tab:orange", ec="k", zorder=3)
    inset.set_aspect("equal")
    inset.set_xlim(-reach - 0.3, reach + 0.3)
    inset.set_ylim(-reach - 0.3, reach + 0.3)
    inset.set_xticks([])
    inset.set_yticks([])
    inset.set_title(f"fittest: {len(angles)} robots, {result.fitness[result.best]:.3f}", fontsize=8)
    save_figure(figure, path)
    plt.close(figure)
