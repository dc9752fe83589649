"""The CLI's output helpers: files written whole, with the permissions an ordinary write gives."""

from __future__ import annotations

import os
import stat

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from craterhaul.output import save_figure, write_json  # noqa: E402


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
