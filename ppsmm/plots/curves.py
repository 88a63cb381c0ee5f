"""A run's training curves from its stages' `losses.jsonl`: the loss (log scale), the learning rate and, where
logged, the gradient norm against the step, one line per stage.

    ppsmm study curves runs/phone-pps [--out runs/phone-pps/curves.png]

Each stage of a run folder logs to `RUN/<stage>/losses.jsonl` (`ppsmm.training.train`; fields in docs/cli.md). A
stage whose rows have no `loss` (DSRL's RL loop logs its `td`, `distill`, `actor` and `temperature` losses) gets
one line per logged quantity; values <= 0 are left out of the log-scale panel (a quantity with none gets no line).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import LogFormatter  # noqa: E402

LOSSES = "losses.jsonl"
NOT_LOSSES = ("step", "lr", "grad_norm")  # the columns of a row that are not a loss
Series = tuple[list[int], list[float]]


def read_losses(run_dir: Path) -> dict[str, list[dict[str, Any]]]:
    """stage -> its logged rows, from every `run_dir/<stage>/losses.jsonl` with at least one row (stages by name).
    A ValueError naming the folder where there are none."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        got = "a file" if run_dir.exists() else "no such folder"
        raise ValueError(f"{run_dir}: expected a run folder (`ppsmm train --out`), got {got}")
    stages = {path.parent.name: _rows(path) for path in sorted(run_dir.glob(f"*/{LOSSES}"))}
    stages = {stage: rows for stage, rows in stages.items() if rows}
    if not stages:
        raise ValueError(f"{run_dir}: expected logged training rows in <stage>/{LOSSES}, found none (a run folder "
                         f"of `ppsmm train` that has trained at least one logged step?)")
    return stages


def _rows(path: Path) -> list[dict[str, Any]]:
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill (a resumed stage drops it too, `ppsmm.train_checkpoint.truncate_log`)
        if isinstance(row, dict) and type(row.get("step")) is int:
            rows.append(row)
    return rows


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def series(rows: list[Mapping[str, Any]], name: str, positive: bool = False) -> Series:
    """(steps, values) of the rows that hold a number under `name` (with `positive`, a number > 0)."""
    points = [(row["step"], float(row[name])) for row in rows
              if _number(row.get(name)) and (not positive or row[name] > 0)]
    return [s for s, _ in points], [v for _, v in points]


def loss_names(rows: list[Mapping[str, Any]]) -> list[str]:
    """The loss columns of a stage's rows: `loss`, or, where none is logged, every numeric column but step, lr and
    gradient norm."""
    if any("loss" in row for row in rows):
        return ["loss"]
    return sorted({k for row in rows for k, v in row.items() if k not in NOT_LOSSES and _number(v)})


def plot_curves(stages: Mapping[str, list[dict[str, Any]]], title: str, out: Path) -> None:
    """Loss (log scale) and, where any stage logs them, learning rate and gradient norm against step: a panel
    each, one line per stage (per stage and logged quantity for a stage without `loss`)."""
    logged = {name for rows in stages.values() for row in rows for name in row}
    panels = ["loss", *(name for name in ("lr", "grad_norm") if name in logged)]
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.4, 2.3 * len(panels) + 0.6), sharex=True, squeeze=False)
    loss_ax, *other = axes[:, 0]
    for stage, rows in stages.items():
        names = loss_names(rows)
        for name in names:
            steps, values = series(rows, name, positive=True)  # a log scale shows no value <= 0
            label = stage if names == ["loss"] else f"{stage}: {name}"
            if steps:
                loss_ax.plot(steps, values, marker=_marker(steps), label=label)
        for ax, name in zip(other, panels[1:]):
            steps, values = series(rows, name)
            if steps:
                ax.plot(steps, values, marker=_marker(steps), label=stage)
    loss_ax.set_yscale("log", nonpositive="mask")
    # Plain numbers (1.5, not 1.5 x 10^0), the in-between ticks labelled only where the loss spans under a decade.
    loss_ax.yaxis.set_major_formatter(LogFormatter(labelOnlyBase=False))
    loss_ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False))
    labels = {"loss": "loss (log)", "lr": "learning rate", "grad_norm": "gradient norm\n(before clipping)"}
    for ax, name in zip(axes[:, 0], panels):
        ax.set_ylabel(labels[name])
        ax.grid(alpha=0.3)
    if loss_ax.lines:  # a stage whose rows hold no positive loss draws nothing to name
        loss_ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("step")
    loss_ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def _marker(steps: list[int]) -> str | None:
    """Points marked on a short curve, so a stage of one logged row (a run shorter than `log_every`) still shows."""
    return "o" if len(steps) <= 30 else None


def _title(run_dir: Path) -> str:
    """The run folder, with its method and task where its `run.json` names them."""
    try:
        info = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return str(run_dir)
    return f"{run_dir}: {info.get('method', '?')} on {info.get('task', '?')}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder (`ppsmm train --out`)")
    parser.add_argument("--out", type=Path, default=None, help="PNG to write (default RUN/curves.png)")
    args = parser.parse_args(argv)
    stages = read_losses(args.run)  # before anything is written
    out = args.out if args.out is not None else args.run / "curves.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_curves(stages, _title(args.run), out)
    print(f"figure: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
