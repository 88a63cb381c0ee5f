"""The budget-axis figure: success over training steps, one line per method, Wilson 95% intervals as bands."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ppsmm.grasp_stages import outcome_order  # noqa: E402

FAILURE_COLORS = ("tab:red", "tab:orange", "tab:purple", "tab:blue", "tab:brown", "tab:gray", "tab:pink")


def budget_curves(series: Mapping[str, Sequence[tuple[int, dict]]], title: str, out: Path) -> None:
    """`series`: method -> `[(step, result), ...]` (result: `success_rate`, `ci95 [lo, hi]`), drawn against the
    step on a log axis when the steps span a factor of 4 or more (1k / 5k / 20k), else a linear one."""
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    steps = sorted({s for points in series.values() for s, _ in points})
    for name, points in series.items():
        points = sorted(points, key=lambda p: p[0])
        xs = [s for s, _ in points]
        (line,) = ax.plot(xs, [100 * r["success_rate"] for _, r in points], marker="o", label=name)
        ax.fill_between(xs, [100 * r["ci95"][0] for _, r in points], [100 * r["ci95"][1] for _, r in points],
                        color=line.get_color(), alpha=0.15)
    if steps and steps[0] > 0 and steps[-1] >= 4 * steps[0]:
        ax.set_xscale("log")
    ax.set_xticks(steps, [f"{s:,}" for s in steps])
    ax.minorticks_off()
    ax.set_xlabel("training steps per stage")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def outcome_bars(rows: Mapping[str, Mapping[str, int]], title: str, out: Path) -> None:
    """`rows`: label (e.g. `task-proxy @ 5,000`) -> `{outcome: episodes}`, drawn top to bottom as horizontal bars
    stacked by how the episodes ended, success first (green), then the grasp stages from the furthest down
    (`outcome_order`), so a shift from one failure to another shows."""
    outcomes = sorted({o for counts in rows.values() for o in counts}, key=outcome_order)
    failures = iter(FAILURE_COLORS * (1 + len(outcomes) // len(FAILURE_COLORS)))
    labels = list(rows)
    fig, ax = plt.subplots(figsize=(6.4, 1.4 + 0.28 * len(labels)))
    left = [0.0] * len(labels)
    for outcome in outcomes:
        shares = [100 * rows[m].get(outcome, 0) / max(1, sum(rows[m].values())) for m in labels]
        ax.barh(labels, shares, left=left, color="tab:green" if outcome == "success" else next(failures),
                label=outcome, height=0.7)
        left = [a + b for a, b in zip(left, shares)]
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("episodes (%)")
    ax.tick_params(axis="y", labelsize=7)
    ax.set_title(title, fontsize=9)
    # ~0.6 in below the axes (whose height grows 0.28 in a row), under the x label
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.6 / (0.5 + 0.28 * len(labels))),
              ncol=min(3, len(outcomes)), frameon=False)
    fig.tight_layout()
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
