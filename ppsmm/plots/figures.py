"""Matplotlib figures for results: success bars with Wilson intervals, grouped bars, curves over gamma."""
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


def grouped_success_bars(groups: dict[str, dict[str, dict]], title: str, out: Path,
                         target: float | None = None) -> None:
    """Bars per category (e.g. task), one colour per group (e.g. base run), each with its 95% interval.

    `groups`: group name -> category -> result dict (`success_rate`, `ci95`); a category a group lacks is left out.
    `target`: a success rate in [0, 1] drawn as a dashed line.
    """
    categories = list(dict.fromkeys(c for results in groups.values() for c in results))
    width = 0.8 / len(groups)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.0 + 0.9 * len(categories)), 3.8))
    for g, (name, results) in enumerate(groups.items()):
        xs = [i - 0.4 + width * (g + 0.5) for i, c in enumerate(categories) if c in results]
        rs = [results[c] for c in categories if c in results]
        rates = [100 * r["success_rate"] for r in rs]
        err = [[100 * (r["success_rate"] - r["ci95"][0]) for r in rs], [100 * (r["ci95"][1] - r["success_rate"]) for r in rs]]
        ax.bar(xs, rates, width, yerr=err, capsize=2, label=name, error_kw={"elinewidth": 0.8})
    if target is not None:
        ax.axhline(100 * target, color="k", lw=0.8, ls="--")
    ax.set_xticks(range(len(categories)), [c.removeprefix("pre-") for c in categories], rotation=30, ha="right")
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%)")
    ax.set_title(textwrap.fill(title, 90), fontsize=9)
    ax.legend(fontsize=7, ncol=len(groups), loc="upper center", bbox_to_anchor=(0.5, -0.42))
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
