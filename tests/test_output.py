"""The CLI's output helpers: files written whole, with the permissions an ordinary write gives."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys

import matplotlib
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from craterhaul.errors import UserError  # noqa: E402
from craterhaul.output import RUN_MARKER, check_output_path, claim_output_dir, save_figure, write_json  # noqa: E402


def test_files_written_atomically_get_the_umask_permissions_not_owner_only(tmp_path):
    umask = os.umask(0o022)
    os.umask(umask)
    write_json(tmp_path / "summary.json", {"success": True})
    figure = plt.figure()
    save_figure(figure, tmp_path / "plot.png")
    plt.close(figure)
    for name in ("summary.json", "plot.png"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask, name  # mkstemp alone: 0o600
    assert sorted(path.name for path in tmp_path.iterdir()) == ["plot.png", "summary.json"]  # no temporaries left


# -- one run per output folder (issue 17: a new run cut an old run.mcap from 17.7 MB to 296 bytes) --------

def _an_old_run(folder):
    folder.mkdir()
    (folder / "run.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 100)
    (folder / "summary.json").write_text(json.dumps({"success": True}))
    (folder / "logs").mkdir()
    (folder / "logs" / "plant.log").write_text("old plant\n")
    return {path.relative_to(folder): path.read_bytes() for path in folder.rglob("*") if path.is_file()}


def _aside(folder):
    (aside,) = folder.parent.glob(f"{folder.name}.previous-*")
    return aside


def test_an_earlier_run_is_moved_aside_whole_and_the_move_is_said(tmp_path, capsys):
    out = tmp_path / "out"
    old = _an_old_run(out)
    assert claim_output_dir(out, "simulate") == out
    aside = _aside(out)
    assert {path.relative_to(aside): path.read_bytes() for path in aside.rglob("*") if path.is_file()} == old
    assert sorted(p.name for p in out.iterdir()) == [RUN_MARKER]  # nothing of the old run beside the new one
    (line,) = capsys.readouterr().err.splitlines()
    assert line == f"craterhaul simulate: --out {out} held an earlier run: moved it to {aside}"


def test_files_that_are_no_run_stay_and_a_second_run_moves_only_the_first_runs_files(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "summary.json").write_text("{}")  # an old run written before the marker existed
    claim_output_dir(out, "plan")
    assert (out / "notes.txt").read_text() == "mine" and not (out / "summary.json").exists()
    assert (_aside(out) / "summary.json").read_text() == "{}"
    (out / "plan.json").write_text("first")
    (out / "extra.txt").write_text("written by the first run")  # any name: the marker knows what was there
    for aside in tmp_path.glob("out.previous-*"):
        aside.rename(tmp_path / "first-aside")
    claim_output_dir(out, "plan")
    assert sorted(p.name for p in out.iterdir()) == [RUN_MARKER, "notes.txt"]
    assert sorted(p.name for p in _aside(out).iterdir()) == [RUN_MARKER, "extra.txt", "plan.json"]


def test_an_empty_or_new_folder_moves_nothing_and_prints_nothing(tmp_path, capsys):
    claim_output_dir(tmp_path / "new" / "deeper", "grip")
    (tmp_path / "empty").mkdir()
    claim_output_dir(tmp_path / "empty", "grip")
    assert capsys.readouterr().err == "" and not list(tmp_path.glob("*.previous-*"))


@pytest.fixture
def live_process():
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    yield child
    child.stdin.close()
    child.wait(timeout=60)


def _marker(folder, pid):
    from craterhaul.output import _process_start

    folder.mkdir(exist_ok=True)
    (folder / "run.mcap").write_bytes(b"being written")
    (folder / RUN_MARKER).write_text(json.dumps({"command": "sil", "pid": pid, "process_start": _process_start(pid),
                                                 "kept": []}))


def test_a_folder_a_live_run_writes_is_refused_and_left_alone(tmp_path, live_process):
    out = tmp_path / "out"
    _marker(out, live_process.pid)
    with pytest.raises(UserError, match=rf"--out {out}: a live run is writing it \(sil, pid {live_process.pid}\)"):
        claim_output_dir(out, "simulate")
    assert (out / "run.mcap").read_bytes() == b"being written" and not list(tmp_path.glob("*.previous-*"))


def test_the_run_of_our_parent_is_ours_to_write_in(tmp_path, live_process, monkeypatch):
    out = tmp_path / "out"
    _marker(out, live_process.pid)
    monkeypatch.setattr("os.getppid", lambda: live_process.pid)  # as the ground station sil starts sees it
    assert claim_output_dir(out, "ground") == out
    assert (out / "run.mcap").read_bytes() == b"being written" and not list(tmp_path.glob("*.previous-*"))


def test_a_dead_runs_folder_is_moved_aside(tmp_path):
    finished = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True, check=True)
    out = tmp_path / "out"
    _marker(out, int(finished.stdout))  # a crashed run: its marker names a pid that is gone
    claim_output_dir(out, "simulate")
    assert (_aside(out) / "run.mcap").read_bytes() == b"being written"


@pytest.mark.parametrize("name, expected", [("", "an empty path"), (" ", "an empty path"),
                                            ("a\0b", "NUL"), ("FILE", "is a file"), ("FILE/sub", "is a file")])
def test_an_output_path_that_cannot_be_a_folder_is_refused_and_nothing_is_created(tmp_path, name, expected,
                                                                                   monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("x")
    with pytest.raises(UserError, match=expected):
        claim_output_dir(name, "sil")
    with pytest.raises(UserError, match=expected):
        check_output_path(name)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]


def test_robots_in_a_result_table_are_named_as_robots_not_as_a_count():
    from craterhaul.output import robots_named

    assert robots_named([]) == "none"
    assert robots_named([0]) == "robot 0"  # a bare "0" in the "robots lost" row read as none lost
    assert robots_named([0, 2]) == "robots 0, 2"
