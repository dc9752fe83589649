"""A campaign's figures: success rate per fault kind, the payload fall-back histogram, the detection-latency CDF."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from craterhaul.output import save_figure  # noqa: E402

FALL_BACK_LIMIT_M = 0.5      # issue 16: payload fall-back at most 0.5 m wherever a robot is lost
DETECTION_LIMIT_S = 1.0      # issue 16: every loss detected within 1 s of sim time


def _values(rows: Sequence[dict], key: str) -> np.ndarray:
    return np.array([r[key] for r in rows if isinstance(r.get(key), int | float) and math.isfinite(r[key])])


def _empty(axis, text: str) -> None:
    axis.text(0.5, 0.5, text, ha="center", va="center", transform=axis.transAxes, color="0.4")


def plot_success_by_kind(by_kind: dict, title: str, path: str | Path) -> None:
    """Bars of the success rate per fault kind, each labelled with succeeded / runs."""
    kinds = list(by_kind)
    rates = [100.0 * by_kind[k]["success_rate"] for k in kinds]
    figure, axis = plt.subplots(figsize=(max(5.0, 0.8 * len(kinds) + 2), 4.5))
    bars = axis.bar(kinds, rates, color="tab:blue", label="runs that succeeded")
    for bar, kind in zip(bars, kinds, strict=True):
        axis.annotate(f"{by_kind[kind]['succeeded']}/{by_kind[kind]['runs']}", (bar.get_x() + bar.get_width() / 2,
                      bar.get_height()), ha="center", va="bottom", fontsize=8)
    axis.set_ylim(0, 110)
    axis.tick_params(axis="x", labelrotation=30)
    for label in axis.get_xticklabels():
        label.set_horizontalalignment("right")
    axis.set_xlabel("fault kind")
    axis.set_ylabel("success rate (%)")
    axis.set_title(title)
    axis.grid(alpha=0.3, axis="y")
    axis.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)  # outside: bars reach 100%
    save_figure(figure, path)
    plt.close(figure)


def plot_fall_back_histogram(rows: Sequence[dict], title: str, path: str | Path) -> None:
    """Histogram of every run's payload fall-back (m), with the issue's 0.5 m bound."""
    values = _values(rows, "payload_fall_back_m")
    figure, axis = plt.subplots(figsize=(7, 4))
    if len(values):
        top = max(float(values.max()), FALL_BACK_LIMIT_M) * 1.05
        axis.hist(values, bins=np.linspace(0.0, top, 30), color="tab:orange", ec="k", lw=0.5,
                  label=f"runs ({len(values)})")
    else:
        _empty(axis, "no run measured a fall-back")
    axis.axvline(FALL_BACK_LIMIT_M, color="tab:red", ls="--", label=f"bound {FALL_BACK_LIMIT_M} m")
    axis.set_xlabel("payload fall-back after the first fault (m)")
    axis.set_ylabel("runs")
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(loc="upper right", fontsize=8)
    save_figure(figure, path)
    plt.close(figure)


def plot_detection_latency_cdf(rows: Sequence[dict], title: str, path: str | Path) -> None:
    """Empirical CDF of the detection latency (s of sim time) of the runs that measured one."""
    values = np.sort(_values(rows, "detection_latency_s"))
    figure, axis = plt.subplots(figsize=(7, 4))
    if len(values):
        axis.step(values, np.arange(1, len(values) + 1) / len(values), where="post", color="tab:blue",
                  label=f"runs with a detection ({len(values)})")
    else:
        _empty(axis, "no run measured a detection latency (needs the fault model)")
    axis.axvline(DETECTION_LIMIT_S, color="tab:red", ls="--", label=f"bound {DETECTION_LIMIT_S} s")
    axis.set_ylim(0, 1.05)
    axis.set_xlabel("detection latency (s of sim time)")
    axis.set_ylabel("fraction of runs")
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(loc="lower right", fontsize=8)
    save_figure(figure, path)
    plt.close(figure)
