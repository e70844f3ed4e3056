"""PNG plots of the benchmark (matplotlib, Agg backend, imported lazily)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["PLOTS_MISSING", "bar_chart", "line_chart"]

PLOTS_MISSING = "matplotlib not installed (pip install 'scatterdet[bench]'): no plots"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bar_chart(path: Path, labels: Sequence[str], series: Mapping[str, Sequence[float]],
              *, title: str, ylabel: str, log: bool = False,
              hatched: Sequence[bool] | None = None) -> str:
    """Grouped bars: one group per label, one bar per series. Returns the file name.
    hatched: per label, True draws its bars hatched (e.g. extrapolated values)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(labels) + 2), 4.0), dpi=110)
    n = max(1, len(series))
    width = 0.8 / n
    for j, (name, values) in enumerate(series.items()):
        xs = [i + (j - (n - 1) / 2) * width for i in range(len(labels))]
        if log:
            values = [v if v > 0 else float("nan") for v in values]
        bars = ax.bar(xs, values, width, label=name)
        for b, h in zip(bars, hatched or [False] * len(labels)):
            if h:
                b.set_hatch("//")
                b.set_alpha(0.6)
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, rotation=25, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if log:
        ax.set_yscale("log")
    if n > 1:
        ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path.name


def line_chart(path: Path, x: Sequence[float], series: Mapping[str, Sequence[float]], *,
               title: str, xlabel: str, ylabel: str, loglog: bool = True) -> str:
    """One line per series over x. Returns the file name."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.5), dpi=110)
    for name, ys in series.items():
        if loglog:  # a log axis cannot show 0
            ys = [y if y > 0 else float("nan") for y in ys]
        ax.plot(x, ys, marker="o", label=name)
    if loglog:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xticks(list(x))
    ax.set_xticklabels([f"{v:g}" for v in x])
    ax.xaxis.set_minor_locator(plt.NullLocator())
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path.name
