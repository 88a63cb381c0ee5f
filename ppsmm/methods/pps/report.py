"""PPS's sections of the bench report (`ppsmm.bench.contrib.REPORT_SECTIONS`): after the main comparison, the
paper's reference, what limits PPS (`report_limits`), the steering strength and the ablations; after robustness,
the steering upper bound with the first-chunk picks and the velocity alignment. Each reads the summary the bench
wrote (`ppsmm.bench.summary`) and draws its own figures."""
from __future__ import annotations

from pathlib import Path

from ppsmm.bench.contrib import REPORT_SECTIONS, ReportSection
from ppsmm.bench.report_tables import ci, outcome_table, pct, rate
from ppsmm.methods.comparison import ABLATIONS, PAPER
from ppsmm.methods.pps.bench import METHOD, UPPER_BOUND_ROWS
from ppsmm.methods.pps.report_limits import limit_rows, limits_section
from ppsmm.plots.figures import curve, success_bars


def _figures(bench, summary: dict, figures: Path) -> list[str]:
    """The limits bars and the gamma curve of each task, where there is something to draw."""
    figs, cfg = [], bench.cfg
    for task, entry in summary["tasks"].items():
        factors = limit_rows(entry, cfg.gamma)
        if len(factors) >= 3:
            success_bars(factors, f"{task}: what limits PPS, {cfg.episodes} episodes, seeds {cfg.seed_start}+",
                         figures / f"limits-{task}.png")
            figs.append(f"limits-{task}")
        if len(entry["gamma"]) >= 2:
            gs = sorted(entry["gamma"], key=float)
            curve([float(g) for g in gs], [entry["gamma"][g] for g in gs], "steering strength gamma",
                  f"{task}: PPS over gamma", figures / f"gamma-{task}.png")
            figs.append(f"gamma-{task}")
    return figs


def results_sections(bench, summary: dict, figures: Path) -> list[str]:
    """The paper's reference, what limits PPS, the steering strength and the ablations."""
    figs = _figures(bench, summary, figures)
    paper = " and ".join(f"{PAPER['success'][t] * 100:.0f}% on {t.capitalize()}" for t in sorted(PAPER["success"]))
    return ([f"Paper reference (authors, their tasks): PPS about {paper}.", ""]
            + limits_section(bench.cfg.gamma, summary, tuple(figs)) + gamma_section(summary, figs)
            + ablation_section(summary))


def study_sections(bench, summary: dict, figures: Path) -> list[str]:
    """The steering upper bound with the first-chunk picks, and the velocity alignment."""
    return upper_bound_section(bench, summary) + alignment_section(bench, summary)


def gamma_section(summary: dict, figs: list[str]) -> list[str]:
    lines = ["## Steering strength", "", "gamma = 0 is the base sampler bit for bit (tests/test_pps.py), so its "
             "row is the base's evaluation.", "", "| task | " + " | ".join(["gamma"]) + " | success | 95% CI |",
             "|---|---|---|---|"]
    for task, entry in summary["tasks"].items():
        for g, r in sorted(entry["gamma"].items(), key=lambda kv: float(kv[0])):
            lines.append(f"| {task} | {g} | {pct(r['success_rate'])} | {ci(r)} |")
    lines.append("")
    for task in summary["tasks"]:
        if f"gamma-{task}" in figs:
            lines += [f"![{task} gamma](figures/gamma-{task}.png)", ""]
    return lines


def ablation_section(summary: dict) -> list[str]:
    lines = ["## Ablations", "", f"Paper (their sim tasks): {PAPER['ablations']}.",
             "", "| task | " + " | ".join(ABLATIONS) + " |", "|---|" + "---|" * len(ABLATIONS)]
    for task, entry in summary["tasks"].items():
        cells = [rate(entry["methods"].get(m)) for m in ABLATIONS]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines + [""]


def _closed_loop_of(entry: dict, row: str, gamma: float) -> dict | None:
    """The closed-loop evaluation behind a first-chunk row, if the bench ran one."""
    if row.startswith(f"{METHOD}@"):
        return entry["gamma"].get(row[len(METHOD) + 1:])
    if row.startswith(UPPER_BOUND_ROWS[0]):
        return entry["upper_bound"].get(row.rsplit("@", 1)[0]) if row.endswith(f"@{gamma}") else None
    return entry["methods"].get(row)


def upper_bound_section(bench, summary: dict) -> list[str]:
    lines = ["## Upper bound and first-chunk picks", "",
             "`privileged` is an oracle task proxy: the flow toward the scripted expert's next chunk given the "
             "simulator state (`ppsmm.diagnostics.privileged`); `pps-privileged` steers the base with it and PPS's "
             "trained reference, `pps-privileged-ref-base` with the base as a perfect reference, both at gamma "
             f"{bench.cfg.gamma}. First chunk: on each evaluation seed, the object the policy's first clean chunk "
             "heads for (nearest expert chunk toward each object, `ppsmm.diagnostics.first_chunk`), open loop.", "",
             "| task | policy | first chunk heads for the right object | closed-loop success |", "|---|---|---|---|"]
    for task, entry in summary["tasks"].items():
        picks = entry.get("first_chunk")
        rows = list(picks["rows"]) if picks else [f"{r}@{bench.cfg.gamma}" for r in entry["upper_bound"]]
        for row in rows:
            share = pct(picks["rows"][row]["right_share"]) if picks else "pending"
            loop = _closed_loop_of(entry, row, bench.cfg.gamma)
            lines.append(f"| {task} | {row} | {share} | "
                         + (rate(loop) if loop else "n/a") + " |")
    lines.append("")
    for task, entry in summary["tasks"].items():
        split = (entry.get("first_chunk") or {}).get("outcomes") or {}
        rows = {f"{row}, first chunk {'right' if side == 'right' else 'elsewhere'} ({sum(c.values())})": c
                for row, sides in split.items() for side, c in sides.items() if c}
        lines += outcome_table(f"How {task}'s episodes ended, by where the first chunk headed (seeds in brackets):",
                                rows, head="policy")
    return lines


def alignment_section(bench, summary: dict) -> list[str]:
    pairs = list(PAPER["cosine"])
    lines = ["## Velocity alignment", "", "Mean cosine similarity of chunk velocities at the states the steered "
             f"sampler visits (gamma {bench.cfg.gamma}, {bench.cfg.alignment_frames} frames of "
             f"{bench.cfg.held_out_demos} held-out expert episodes no method trained on, 10 steps); tuned = "
             "the base LoRA-fine-tuned on the demos without the new modality (the `lora` method, same budget).", "",
             "| task | " + " | ".join(pairs) + " |", "|---|" + "---|" * len(pairs),
             "| paper | " + " | ".join(f"{PAPER['cosine'][p]:.3f}" for p in pairs) + " |"]
    for task, entry in summary["tasks"].items():
        if entry["alignment"]:
            lines.append(f"| {task} | " + " | ".join(f"{entry['alignment'][p]:.3f}" if p in entry["alignment"]
                                                      else "pending" for p in pairs) + " |")
    lines.append("")
    for task in summary["tasks"]:
        if (bench.out / "figures" / f"steering-{task}.png").exists():
            lines += [f"![{task} steering](figures/steering-{task}.png)", ""]
    return lines


REPORT_SECTIONS.register("pps-results")(ReportSection(METHOD, "results", results_sections))
REPORT_SECTIONS.register("pps-studies")(ReportSection(METHOD, "studies", study_sections))
