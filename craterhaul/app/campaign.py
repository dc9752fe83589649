"""Seeded campaigns of missions (issue 16): N variations of one profile, run on a Dask cluster.

Every variation is drawn from the profile's `[campaign]` ranges by a numpy Generator of its own,
spawned from the campaign's seed (`--seed`, else `campaign.seed`, else `mission.seed`), so the
same command draws the same runs, and the first k runs of a longer campaign are those of a k-run one.
A run is the mission with its draw applied: its mission.seed and surface seed, a factor on every
sensor noise, and its faults, a list of dicts {kind, target, start_s, duration_s, magnitude}.

Faults reach the run as the profile's `[[faults]]` entries (`craterhaul.faults`, docs/faults.md): each
run's drawn faults are added to the profile's own. A link fault's peer is drawn among the other robots
or every other robot (-1); a model mismatch's quantity among `MISMATCH_QUANTITIES`; one magnitude range
serves every kind, in the kind's own unit.

A run is `run_in_process` (the mission in the worker's process, `craterhaul.app.mission.run_mission`)
or `run_sil` (a `craterhaul sil` subprocess on a port of its own, stopped at `campaign.wall_limit_s`,
killed 10 s later, and every process it started gone before the run returns).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from craterhaul.faults import EVERY_PEER, KIND_NAMES, KINDS, LINK_KINDS, MISMATCH_QUANTITIES, FaultKind
from craterhaul.profile import Profile, ProfileError, dump_toml, profile_from_dict, profile_to_dict

NO_FAULT = "none"
SENSOR_NOISES = ("imu_noise_m_s2", "beacon_noise_m", "load_cell_noise_n", "tension_noise_n", "payload_fix_noise_m")
KILL_GRACE_S = 10.0          # a --sil run past its wall limit is stopped (SIGTERM), then killed this much later
RUN_MARK = "CRATERHAUL_CAMPAIGN_RUN"  # in the environment of every process a --sil run starts
CAMPAIGN_MARK = "CRATERHAUL_CAMPAIGN"  # in the environment of the campaign's workers and of every process they start
STOP_GRACE_S = 6.0  # a campaign stopped: its sil runs get SIGTERM (they stop their processes), SIGKILL after this


@dataclass(frozen=True)
class RunSpec:
    """One run's draw."""
    index: int
    seed: int
    surface_seed: int
    sensor_noise_scale: float
    faults: tuple[dict, ...]

    @property
    def kind(self) -> str:
        """The run's fault kinds joined by '+', or 'none'."""
        return "+".join(f["kind"] for f in self.faults) or NO_FAULT


def campaign_seed(profile: Profile, override: int | None = None) -> int:
    if override is not None:
        return override
    return profile.campaign.seed or profile.mission.seed


def draw_runs(profile: Profile, runs: int, seed: int) -> list[RunSpec]:
    """`runs` variations, run i from the i-th Generator spawned from `seed` (independent of `runs`)."""
    campaign = profile.campaign
    targets = campaign.targets or list(range(profile.robots.count))
    specs = []
    for index, child in enumerate(np.random.SeedSequence(seed).spawn(runs)):
        rng = np.random.default_rng(child)
        mission_seed = int(rng.integers(campaign.seeds[0], campaign.seeds[1], endpoint=True))
        surface_seed = int(rng.integers(0, 2**32 - 1, endpoint=True))
        noise = float(rng.uniform(*campaign.sensor_noise_scale))
        faults = []
        for _ in range(campaign.faults_per_run):
            fault = _draw_fault(rng, campaign, targets, profile.robots.count)
            if fault is not None:
                faults.append(fault)
        specs.append(RunSpec(index, mission_seed, surface_seed, noise, tuple(faults)))
    return specs


def _draw_fault(rng: np.random.Generator, campaign, targets: list[int], robots: int) -> dict | None:
    """One fault (None for 'none'); every field is drawn whatever the kind, so one kind's draw never shifts
    the next's."""
    kind = str(campaign.fault_kinds[int(rng.integers(len(campaign.fault_kinds)))])
    target = int(targets[int(rng.integers(len(targets)))])
    start = round(float(rng.uniform(*campaign.start_s)), 3)
    duration = round(float(rng.uniform(*campaign.duration_s)), 3)
    magnitude = round(float(rng.uniform(*campaign.magnitude)), 4)
    peers = [EVERY_PEER, *[robot for robot in range(robots) if robot != target]]
    peer = int(peers[int(rng.integers(len(peers)))])
    quantity = str(MISMATCH_QUANTITIES[int(rng.integers(len(MISMATCH_QUANTITIES)))])
    if kind == NO_FAULT:
        return None
    fault = {"kind": kind, "target": target, "start_s": start, "duration_s": duration, "magnitude": magnitude}
    if kind in LINK_KINDS:
        fault["peer"] = peer
    if kind == FaultKind.MODEL_MISMATCH:
        fault["quantity"] = quantity
    return fault


def run_profile(profile: Profile, spec: RunSpec) -> Profile:
    """The profile of one run: the draw applied, and checked by the loader as a whole."""
    data = profile_to_dict(profile)
    data["mission"]["seed"] = spec.seed
    data["surface"]["seed"] = spec.surface_seed
    for key in SENSOR_NOISES:
        data["sensors"][key] = data["sensors"][key] * spec.sensor_noise_scale
    if profile.campaign.time_limit_s > 0:
        data["mission"]["time_limit_s"] = profile.campaign.time_limit_s
    data["faults"] = [*data["faults"], *(dict(fault) for fault in spec.faults)]
    return profile_from_dict(data, source=profile.source)


def check_campaign(profile: Profile) -> None:
    """Every kind at both ends of the magnitude and noise ranges makes a profile the loader accepts, or a
    one-line ProfileError names the campaign key, the kind and the value."""
    campaign = profile.campaign
    for i, kind in enumerate(campaign.fault_kinds):
        if kind not in (NO_FAULT, *KIND_NAMES):
            raise ProfileError(f"campaign.fault_kinds[{i}] = {kind!r}: not a fault kind (allowed: "
                               f"{', '.join((NO_FAULT, *KIND_NAMES))})")
    _check_faults_within_the_runs(profile)
    peer = EVERY_PEER
    for kind in dict.fromkeys(campaign.fault_kinds):
        for magnitude in dict.fromkeys(campaign.magnitude):
            for noise in dict.fromkeys(campaign.sensor_noise_scale):
                faults = () if kind == NO_FAULT else ({"kind": kind, "target": (campaign.targets or [0])[0],
                                                       "peer": peer, "start_s": campaign.start_s[0],
                                                       "duration_s": campaign.duration_s[0],
                                                       "magnitude": magnitude},)
                try:
                    run_profile(profile, RunSpec(0, campaign.seeds[0], 0, noise, faults))
                except ProfileError as error:
                    text = str(error)
                    if text.startswith("campaign."):
                        raise
                    raise ProfileError(f"campaign.fault_kinds {kind!r} with campaign.magnitude {magnitude:g} and "
                                       f"sensor_noise_scale {noise:g}: {text}") from None


def _check_faults_within_the_runs(profile: Profile) -> None:
    """A fault drawn, or given in the profile, to start at or after the runs' time limit never acts: its run would
    count as one that survived it (and a `--sil` run's profile file is refused by the loader)."""
    campaign = profile.campaign
    limit = campaign.time_limit_s or profile.mission.time_limit_s
    named = "campaign.time_limit_s" if campaign.time_limit_s else "mission.time_limit_s"
    timed = [kind for kind in campaign.fault_kinds if kind != NO_FAULT and KINDS[FaultKind(kind)].timed]
    if timed and campaign.faults_per_run and campaign.start_s[1] >= limit:
        raise ProfileError(f"campaign.start_s = {list(campaign.start_s)!r}: a fault drawn to start at "
                           f"{campaign.start_s[1]:g} s never acts in runs of {named} = {limit:g} s; keep the "
                           "range below it")
    for i, fault in enumerate(profile.faults):
        if KINDS[FaultKind(fault.kind)].timed and fault.start_s >= limit:
            raise ProfileError(f"faults[{i}].start_s = {fault.start_s!r}: at or after {named} = {limit:g} s; "
                               "the campaign's runs end before it acts")


def describe_faults(faults: Sequence[dict]) -> str:
    """A run's faults in one CSV cell: kind(target robot, start+duration s, magnitude), joined by ';'."""
    def one(fault: dict) -> str:
        robots = f"robot {fault['target']}" + (f"-{fault['peer']}" if "peer" in fault else "")
        about = f", {fault['quantity']}" if "quantity" in fault else ""
        timing = f"{fault['start_s']:g}+{fault['duration_s']:g} s"
        return f"{fault['kind']}({robots}, {timing}, {fault['magnitude']:g}{about})"

    return ";".join(one(fault) for fault in faults) or NO_FAULT


# ------------------------------------------------------------------------------------------------
# Figures of one run


def payload_fall_back(payload_positions: np.ndarray, times: np.ndarray, profile: Profile, since_s: float) -> float:
    """The payload's largest retreat along its climb (start to goal), metres, at or after `since_s`: the
    highest progress reached so far less the progress then."""
    positions = np.asarray(payload_positions, dtype=float)
    if len(positions) == 0:
        return 0.0
    start, goal = np.asarray(profile.payload.start[:2]), np.asarray(profile.payload.goal[:2])
    direction = (goal - start) / max(float(np.linalg.norm(goal - start)), 1e-9)
    progress = (positions[:, :2] - start) @ direction
    drop = np.maximum.accumulate(progress) - progress
    after = np.asarray(times) >= since_s
    return float(drop[after].max()) if after.any() else 0.0


def _row(spec: RunSpec, summary: dict, fall_back: float | None, slips: int | None, wall_s: float) -> dict:
    latency = summary.get("detection_latency_s")
    return {"run": spec.index, "seed": spec.seed, "surface_seed": spec.surface_seed,
            "sensor_noise_scale": spec.sensor_noise_scale, "kind": spec.kind, "faults": [dict(f) for f in spec.faults],
            "end": summary.get("end", ""), "success": bool(summary.get("success", False)),
            "payload_fall_back_m": fall_back, "detection_latency_s": latency,
            "max_released_at_once": summary.get("max_released_at_once"),
            "failed_grips": summary.get("failed_grips"), "slips": slips, "hops": summary.get("hops"),
            "goal_error_m": summary.get("goal_error_m"), "sim_time_s": summary.get("sim_time_s"),
            "wall_time_s": wall_s, "error": ""}


def run_in_process(profile: Profile, spec: RunSpec) -> dict:
    """One run in this process (on a Dask worker: the worker's), as a campaign row."""
    from craterhaul.app.mission import run_mission

    began, cpu = time.perf_counter(), time.process_time()
    run = run_profile(profile, spec)
    result = run_mission(run)
    since = min((f["start_s"] for f in spec.faults), default=0.0)
    fall_back = payload_fall_back(result.payload_positions, result.times, run, since)
    row = _row(spec, result.summary, fall_back, result.summary.get("slips"), time.perf_counter() - began)
    row["cpu_time_s"] = time.process_time() - cpu  # campaign.json only: what the run cost a core, whatever the load
    return row


# ------------------------------------------------------------------------------------------------
# A run as separate processes


def _marked_processes(mark: str, variable: str = RUN_MARK, runs_only: bool = False) -> list:
    """Every live process whose environment carries variable=mark (children reparented to init included);
    with `runs_only`, only those that also belong to a --sil run (carry a RUN_MARK): not the cluster's own
    workers, nannies and resource tracker, which close with the cluster."""
    import psutil

    found, own = [], os.getpid()
    for process in psutil.process_iter():
        try:
            environment = process.environ() if process.pid != own else {}
            if environment.get(variable) == mark and (not runs_only or RUN_MARK in environment):
                found.append(process)
        except (psutil.Error, OSError):
            continue
    return found


def end_marked_processes(mark: str, deadline_s: float = 20.0) -> int:
    """SIGKILL every process of one --sil run still alive, then wait (with a deadline) until none is;
    the number that had to be killed."""
    import psutil

    left = _marked_processes(mark)
    for process in left:
        with_suppressed(process.kill)
    _, alive = psutil.wait_procs(left, timeout=deadline_s)
    if alive:
        raise RuntimeError(f"--sil run {mark}: {len(alive)} process(es) survived SIGKILL for {deadline_s:.0f} s")
    return len(left)


def stop_campaign_processes(mark: str, grace_s: float = STOP_GRACE_S) -> int:
    """A stopped campaign: SIGTERM every `craterhaul sil` its runs started (each stops its own processes and
    finishes its log), then SIGKILL whatever of the campaign is left after `grace_s`; how many were left."""
    import psutil

    runs = [p for p in _marked_processes(mark, CAMPAIGN_MARK, runs_only=True) if _is_sil(p)]
    for process in runs:
        with_suppressed(process.terminate)
    psutil.wait_procs(runs, timeout=grace_s)
    left = _marked_processes(mark, CAMPAIGN_MARK, runs_only=True)
    for process in left:
        with_suppressed(process.kill)
    psutil.wait_procs(left, timeout=grace_s)
    return len(left)


def _is_sil(process) -> bool:
    import psutil

    try:
        return "sil" in process.cmdline()[3:4]  # python -m craterhaul.app.cli sil ...
    except (psutil.Error, OSError):
        return False


def with_suppressed(action: Callable[[], object]) -> None:
    import psutil

    try:
        action()
    except (psutil.Error, ProcessLookupError):
        pass


def _wait_bounded(process: subprocess.Popen, limit_s: float) -> str:
    """Wait for the sil process: '' when it ended by itself, else how it was ended (SIGTERM at the
    limit, SIGKILL of its group 10 s later)."""
    try:
        process.wait(limit_s)
        return ""
    except subprocess.TimeoutExpired:
        pass
    with_suppressed(lambda: process.send_signal(signal.SIGTERM))
    try:
        process.wait(KILL_GRACE_S)
        return f"stopped at the wall limit ({limit_s:g} s)"
    except subprocess.TimeoutExpired:
        with_suppressed(lambda: os.killpg(process.pid, signal.SIGKILL))
        process.wait()
        return f"killed {KILL_GRACE_S:g} s past the wall limit ({limit_s:g} s)"


def run_sil(profile: Profile, spec: RunSpec) -> dict:
    """One run as `craterhaul sil` processes on ports of its own (sil takes free ones), as a campaign row."""
    began = time.perf_counter()
    run = run_profile(profile, spec)
    mark = uuid.uuid4().hex
    with tempfile.TemporaryDirectory(prefix="craterhaul-campaign-") as work:
        path = Path(work) / "profile.toml"
        path.write_text(dump_toml(profile_to_dict(run)))
        out = Path(work) / "run"
        command = [sys.executable, "-m", "craterhaul.app.cli", "sil", str(path), "--out", str(out), "--quiet"]
        with open(Path(work) / "sil.log", "wb") as log:
            process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                       start_new_session=True, env={**os.environ, RUN_MARK: mark})
            try:
                ended = _wait_bounded(process, run.campaign.wall_limit_s)
            finally:
                killed = end_marked_processes(mark)
        summary_path = out / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        bus = json.loads((out / "bus.json").read_text()) if (out / "bus.json").exists() else {}
        tail = (Path(work) / "sil.log").read_text(errors="replace").strip().splitlines()[-1:] or [""]
    row = _row(spec, summary, _sil_fall_back(summary), summary.get("slips"), time.perf_counter() - began)
    row["exit_code"], row["left_behind_killed"], row["port"] = process.returncode, killed, bus.get("port")
    if ended or not summary:
        row["error"] = ended or f"no summary (exit {process.returncode}): {tail[0][:200]}"
        row["end"] = row["end"] or "no summary"
    return row


def _sil_fall_back(summary: dict) -> float | None:
    at_loss, lowest = summary.get("payload_y_at_loss"), summary.get("payload_lowest_y_after_loss")
    if isinstance(at_loss, int | float) and isinstance(lowest, int | float):
        return max(0.0, float(at_loss) - float(lowest))
    return None


# ------------------------------------------------------------------------------------------------
# The campaign on a cluster


def error_row(spec: RunSpec, error: BaseException) -> dict:
    row = _row(spec, {}, None, None, float("nan"))
    row["end"], row["error"] = "error", f"{type(error).__name__}: {' '.join(str(error).split())[:300]}"
    return row


def run_campaign(client, profile: Profile, specs: Sequence[RunSpec], sil: bool = False,
                 progress: Callable[[int, int, dict], None] | None = None) -> list[dict]:
    """Every run on the client's cluster; rows in run order. A run that raises is a row with its error."""
    from distributed import as_completed

    runner = run_sil if sil else run_in_process
    token = uuid.uuid4().hex[:8]
    futures = {client.submit(runner, profile, spec, key=f"campaign-{token}-run-{spec.index}", pure=False): spec
               for spec in specs}
    rows: dict[int, dict] = {}
    for future in as_completed(futures):
        spec = futures[future]
        try:
            rows[spec.index] = future.result()
        except Exception as error:  # noqa: BLE001 - a run's bug is that run's row, the campaign goes on
            rows[spec.index] = error_row(spec, error)
        future.release()
        if progress is not None:
            progress(len(rows), len(specs), rows[spec.index])
    return [rows[spec.index] for spec in specs]


def aggregate(rows: Sequence[dict]) -> dict:
    """Campaign figures: success rate per fault kind, most released at once, worst fall-back and latency."""
    kinds: dict[str, dict] = {}
    for row in rows:
        for kind in row["kind"].split("+"):
            entry = kinds.setdefault(kind, {"runs": 0, "succeeded": 0})
            entry["runs"] += 1
            entry["succeeded"] += int(row["success"])
    for entry in kinds.values():
        entry["success_rate"] = entry["succeeded"] / entry["runs"]

    def most(key: str):
        values = [row[key] for row in rows if isinstance(row.get(key), int | float) and math.isfinite(row[key])]
        return max(values) if values else None

    return {"runs": len(rows), "succeeded": sum(int(r["success"]) for r in rows),
            "errors": sum(1 for r in rows if r["error"]), "by_kind": dict(sorted(kinds.items())),
            "max_released_at_once": most("max_released_at_once"),
            "max_payload_fall_back_m": most("payload_fall_back_m"),
            "max_detection_latency_s": most("detection_latency_s"), "slips": sum(r["slips"] or 0 for r in rows),
            "failed_grips": sum(r["failed_grips"] or 0 for r in rows)}


CSV_FIELDS = ("run", "seed", "faults", "end", "success", "payload_fall_back_m", "detection_latency_s",
              "max_released_at_once", "failed_grips", "slips", "hops", "goal_error_m", "sim_time_s",
              "sensor_noise_scale", "surface_seed", "wall_time_s", "error")


def csv_text(rows: Sequence[dict]) -> str:
    """campaign.csv: one row per run; empty cells where a figure does not apply (no fault model yet)."""
    import csv
    import io

    def cell(key: str, value):
        if key == "faults":
            return describe_faults(value)
        if value is None:
            return ""
        if isinstance(value, bool):
            return int(value)
        if isinstance(value, float):
            return "" if not math.isfinite(value) else f"{value:.6g}" if key != "wall_time_s" else f"{value:.3f}"
        return value

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_FIELDS)
    for row in rows:
        writer.writerow([cell(key, row.get(key)) for key in CSV_FIELDS])
    return buffer.getvalue()


def spec_dict(spec: RunSpec) -> dict:
    return dataclasses.asdict(spec)


__all__ = ["RunSpec", "aggregate", "campaign_seed", "check_campaign", "csv_text", "describe_faults", "draw_runs",
           "end_marked_processes", "payload_fall_back", "run_campaign", "run_in_process",
           "run_profile", "run_sil"]
