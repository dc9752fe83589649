"""A campaign stopped by SIGTERM or Ctrl-C ends every process its runs started, within seconds, and still
writes the runs it finished."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
from conftest import wait_for

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _descendants(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _a_run_is_flying(pid: int) -> list[psutil.Process]:
    """The campaign's processes once one of its --sil runs has a robot process up (else [])."""
    processes = _descendants(pid)
    for process in processes:
        try:
            if "fsw" in process.cmdline():
                return processes
        except psutil.Error:
            continue
    return []


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT])
def test_a_stopped_sil_campaign_leaves_no_process_and_writes_what_it_finished(tmp_path, how):
    out = tmp_path / "campaign"
    campaign = subprocess.Popen([sys.executable, "-m", "craterhaul.app.cli", "campaign",
                                 str(ROOT / "mission_profiles" / "climb_up_15deg_process_faults.toml"), "--runs", "3",
                                 "--sil", "--out", str(out), "--quiet"], stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    processes: list[psutil.Process] = []

    def flying() -> bool:
        processes[:] = _a_run_is_flying(campaign.pid)
        return bool(processes) or campaign.poll() is not None

    wait_for(flying, "a run's robots up", 240.0)  # a hang guard only: a run's robots are up in seconds
    assert processes, "no run started"
    campaign.send_signal(how)
    stdout, stderr = campaign.communicate(timeout=120)
    assert campaign.returncode == (143 if how == signal.SIGTERM else 130), stdout + stderr
    assert f"stopped by {signal.Signals(how).name}" in stderr, stderr
    _, alive = psutil.wait_procs(processes, timeout=5)
    assert [p.pid for p in alive] == [], [p.cmdline() for p in alive]
    result = json.loads((out / "campaign.json").read_text())
    assert result["stopped_by"] == signal.Signals(how).name and result["runs_done"] == len(result["runs"]) < 3
    assert "Traceback" not in stderr
