"""PNG plots of the evaluation (matplotlib, Agg backend: no display needed).

Each function takes plain numbers (label -> values) and writes one PNG; NaN values are left out of a
plot rather than drawn as zero.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: files only, never a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

Series = Mapping[str, Mapping[str, float]]  # label -> key -> value


def _finite(value: float | None) -> bool:
    return value is not None and math.isfinite(value)


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def grouped_bars(
    path: Path,
    series: Series,
    keys: Sequence[str],
    key_labels: Sequence[str],
    title: str,
    ylabel: str,
    ylim: tuple[float, float] | None = None,
    errors: Series | None = None,
) -> Path:
    """One group of bars per key (e.g. per class), one bar per series label; missing values skipped."""
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(keys) + 2) + 3.0, 4.0))
    width = 0.8 / max(1, len(series))
    x = np.arange(len(keys))
    for i, (label, values) in enumerate(series.items()):
        heights = [values.get(k) for k in keys]
        shown = [j for j, h in enumerate(heights) if _finite(h)]
        if not shown:
            continue
        err = None
        if errors is not None and label in errors:
            err = [errors[label].get(keys[j], 0.0) for j in shown]
            err = [e if _finite(e) else 0.0 for e in err]
        ax.bar(
            x[shown] + (i - (len(series) - 1) / 2) * width,
            [heights[j] for j in shown],
            width,
            label=label,
            yerr=err,
            capsize=3 if err else 0,
        )
    ax.set_xticks(
        x, key_labels, rotation=30 if len(keys) > 5 else 0, ha="right" if len(keys) > 5 else "center"
    )
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if ylim is not None:
        ax.set_ylim(*ylim)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def horizon_lines(path: Path, series: Mapping[str, Mapping[int, float]], title: str, ylabel: str) -> Path:
    """One line per label over the horizons (seconds) it has finite values for."""
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for label, values in series.items():
        points = sorted((t, v) for t, v in values.items() if _finite(v))
        if points:
            style = "--" if label.startswith("paper") else "-"
            ax.plot([p[0] for p in points], [p[1] for p in points], style, marker="o", label=label)
    horizons = sorted({t for values in series.values() for t in values})
    ax.set_xticks(horizons)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)
