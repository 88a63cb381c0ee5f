"""Matplotlib figures for results: success bars with Wilson intervals, curves over gamma."""
from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def success_bars(results: Sequence[dict], title: str, out: Path) -> None:
    """One bar per result dict (`method`, `success_rate`, `ci95`), with its 95% interval."""
    fig, ax = plt.subplots(figsize=(max(4.5, 1.2 + 1.1 * len(results)), 3.4))
    names = [r["method"] for r in results]
    rates = [100 * r["success_rate"] for r in results]
    lo = [100 * (r["success_rate"] - r["ci95"][0]) for r in results]
    hi = [100 * (r["ci95"][1] - r["success_rate"]) for r in results]
    ax.bar(names, rates, yerr=[lo, hi], capsize=4, color=["#999999" if n == "base" else "#3b7dd8" for n in names])
    for i, (rate, r) in enumerate(zip(rates, results)):
        top = 100 * r["ci95"][1]  # above the interval's cap, so the label never hides it
        ax.text(i, top + 2, f"{rate:.0f}% (n={r['episodes']})", ha="center", va="bottom", fontsize=8)
    ax.set_ylim(0, 115)
    ax.set_ylabel("success rate (%)")
    ax.set_title(textwrap.fill(title, 48), fontsize=9)
    ax.tick_params(axis="x", labelrotation=20)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def curve(xs: Sequence[float], results: Sequence[dict], xlabel: str, title: str, out: Path) -> None:
    """Success rate with its interval band against a parameter (the gamma sweep)."""
    fig, ax = plt.subplots(figsize=(4.2, 3.0))
    rates = [100 * r["success_rate"] for r in results]
    ax.plot(xs, rates, marker="o")
    ax.fill_between(xs, [100 * r["ci95"][0] for r in results], [100 * r["ci95"][1] for r in results], alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
