"""The bench report's generic sections after the main comparison, each a list of markdown lines read off the
summary: the training budget and its axis, grasps, robustness, cost. A method's own sections (PPS: what limits it,
steering strength, ablations, the upper bound and first-chunk picks, velocity alignment) are its
`ppsmm.bench.contrib.REPORT_SECTIONS`."""
from __future__ import annotations

from ppsmm.bench.machines import UNRECORDED
from ppsmm.bench.report_tables import budget_outcomes, grasp_rows, outcome_table, pct, rate, row_title
from ppsmm.flops import gflops
from ppsmm.methods.comparison import display_name

def stage_lr_text(stage_lr) -> str:
    return "".join(f", {stage} stage {lr:g}" for stage, lr in sorted(stage_lr.items()))


def budget_section(bench, summary: dict, figs: list[str]) -> list[str]:
    cfg, points = bench.cfg, bench.cfg.budget_points()
    lines = ["## Training budget", "", "Steps and peak learning rate of every trained stage, as each run recorded "
             "them, and the seconds its training process was stopped (a `kill -STOP`, a machine asleep), which its "
             "wall time leaves out (`ppsmm.train_clock`); `-`: a stage trained before stages recorded them, whose "
             "wall time counts its stops.", "", "| task | method | stage | steps | peak lr | stopped (s) |",
             "|---|---|---|---|---|---|"]
    for task, entry in summary["tasks"].items():
        for m, stages in entry["stages"].items():
            for stage, b in stages.items():
                lr = "-" if b.get("lr") is None else f"{b['lr']:g}"
                stopped = "-" if b.get("paused_seconds") is None else f"{b['paused_seconds']:.0f}"
                lines.append(f"| {task} | {m} | {stage} | {b.get('steps')} | {lr} | {stopped} |")
    lines.append("")
    if not cfg.budget_labels():
        return lines
    lines += [f"Success at {', '.join(f'{s:,}' for s in points)} steps of each stage (Wilson 95% intervals; "
              f"{cfg.episodes} episodes, the main table's seeds). The {points[-1]:,}-step column is the main "
              "evaluation when it is the stage's last step. PPS at step s is the *final* reference (stage 1 "
              "always runs to its end, and stage 2 starts from it) plus the task proxy after s steps of stage 2; "
              "`task-proxy` is that task proxy alone.", "",
              "| task | method | " + " | ".join(f"step {s:,}" for s in points) + " |",
              "|---|---|" + "---|" * len(points)]
    for task, entry in summary["tasks"].items():
        for m in cfg.budget_labels():
            got = entry["budget"].get(m, {})
            cells = [rate(got.get(str(s))) for s in points]
            lines.append(f"| {task} | {m} | " + " | ".join(cells) + " |")
    lines.append("")
    for task in summary["tasks"]:
        if f"budget-{task}" in figs:
            lines += [f"![{task} budget](figures/budget-{task}.png)", ""]
    lines += _budget_outcome_tables(summary, figs)
    return lines


def _budget_outcome_tables(summary: dict, figs: list[str]) -> list[str]:
    """The budget axis's episodes by how they ended: whether more steps change what a method gets wrong (e.g. the
    right object chosen but grasped less often), which its success column alone does not tell."""
    lines = []
    for task, entry in summary["tasks"].items():
        lines += outcome_table(f"How {task}'s budget-axis episodes ended:", budget_outcomes(entry))
        if f"budget-outcomes-{task}" in figs:
            lines += [f"![{task} budget outcomes](figures/budget-outcomes-{task}.png)", ""]
    return lines


def grasp_section(summary: dict, figs: list[str]) -> list[str]:
    """Failed episodes by the furthest stage their grasps reached (`ppsmm.diagnostics.grasps`): a right choice not
    completed (closed at the target, missed it) reads apart from a wrong one (held a decoy) and from a policy that
    never commits (never closed), which the task's outcome lumps together as "no phone lifted"."""
    if not any(entry.get("grasps") for entry in summary["tasks"].values()):
        return []
    lines = ["## How the grasps went", "", "Each row's evaluation run again with the task's per-episode grasp "
             "record (or, where the evaluation logged that record as it ran, counted from its own episodes: no "
             "replay needed): a failed episode is counted under the furthest stage any of its grasps reached "
             "(closed at an object: the grasp point within its footprint + 1 cm and 3 cm of its centre height; held: both fingers "
             "on it; lifted: raised 8 cm) and the object that reached it. `identical`: episodes of the recorded "
             "evaluation replayed exactly (success, steps, outcome): all of them, and the counts describe that "
             "evaluation's episodes; fewer, and the weights differ (a run trained again, *Rebuilt run* above) or "
             "the evaluation ran on another machine, whose floating-point path can end a closed-loop episode "
             "differently; the counts then describe the replayed episodes (their successes in the first column).",
             ""]
    for task, entry in summary["tasks"].items():
        if not entry.get("grasps"):
            continue
        lines += outcome_table(f"How {task}'s episodes went, grasp by grasp:", grasp_rows(entry), head="row")
        replays = {row: g for row, g in entry["grasps"].items() if g.get("identical") is not None}
        notes = {g.get("machine") for g in replays.values()}
        one = len(notes) == 1  # one machine note for every row: said once
        replayed = [f"{row} {g['identical']}/{g['episodes']}" + ("" if one else f" ({g.get('machine')})")
                    for row, g in replays.items()]
        if replayed:
            where = f"; {next(iter(notes))}" if one and None not in notes else ""
            lines += [f"Replayed identically ({task}{where}): " + ", ".join(replayed) + ".", ""]
        read = [row for row, g in entry["grasps"].items() if not g["replayed"]]
        if read:
            lines += [f"Counted from the evaluation's own episodes ({task}): " + ", ".join(read) + ".", ""]
        if f"grasps-{task}" in figs:
            lines += [f"![{task} grasps](figures/grasps-{task}.png)", ""]
    return lines


def robustness_section(summary: dict, figs: list[str]) -> list[str]:
    lines = ["## Robustness", "", "The task's perturbation (the target object displaced or knocked away) applied once "
             "at a fixed step, on the same seeds as the undisturbed runs. `task-proxy` (PPS's task proxy alone, a "
             "diagnostic) tells whether a steered variant's drop comes from the proxy or from the combination.", "",
             "| task | method | undisturbed | perturbed | 95% CI | change | step |", "|---|---|---|---|---|---|---|"]
    for task, entry in summary["tasks"].items():
        for m, r in entry["robustness"].items():
            lines.append(f"| {task} | {m} | {pct(r['undisturbed'])} | {pct(r['perturbed'])} | "
                         f"[{100 * r['perturbed_ci95'][0]:.0f}, {100 * r['perturbed_ci95'][1]:.0f}] | "
                         f"{-100 * r['drop']:+.0f} pts | {r['perturb_at']} |")
    lines.append("")
    for task in summary["tasks"]:
        if f"robustness-{task}" in figs:
            lines += [f"![{task} robustness](figures/robustness-{task}.png)", ""]
    return lines


def _cost_rows(entry: dict, primary: str) -> list[str]:
    """The methods of a task's cost table: the primary first, then every other trained method in table order."""
    flops = entry.get("flops_per_step") or {}
    trained = [m for m, r in entry["methods"].items() if r.get("train_seconds") or m in flops]
    return [m for m in dict.fromkeys([primary, *trained]) if m in entry["methods"] or m in flops]


def cost_section(summary: dict, batches: tuple[int, ...], primary: str) -> list[str]:
    """Training wall time and FLOPs per step of every trained method against the primary's, and each method's
    chunk latency over the base's (measured side by side)."""
    lines = ["## Cost", "", "Training wall time of all stages (on the machines named under the table: wall times "
             "compare only within one machine, FLOPs everywhere), against the primary method's "
             f"({display_name(primary)}); FLOPs of one training step of each stage (forward and backward, matrix "
             "products, convolutions and attention, counted by PyTorch's `FlopCounterMode`; the same batch for every "
             "method, for the methods that count them); and each method's chunk latency over the base's, measured "
             "side by side.", "",
             f"| task | method | train (s) | / {display_name(primary)} | step FLOPs (per stage) | "
             + " | ".join(f"chunk / base, batch {b}" for b in batches) + " |",
             "|---|---|---|---|---|" + "---|" * len(batches)]
    for task, entry in summary["tasks"].items():
        flops, mine = entry.get("flops_per_step") or {}, entry["methods"].get(primary) or {}
        for m in _cost_rows(entry, primary):
            row = entry["methods"].get(m) or {}
            seconds = row.get("train_seconds")
            cells = [f"{seconds:.0f}" if seconds else "pending",
                     f"{seconds / mine['train_seconds']:.2f}x" if seconds and mine.get("train_seconds") else "pending"]
            stages = flops.get(m)
            cells.append(", ".join(f"{stage} {gflops(n)}" for stage, n in stages.items()) if stages else "pending")
            ours, base = row.get("chunk_latency_ms") or {}, row.get("base_chunk_latency_ms_same_run") or {}
            cells += [f"{ours[k] / base[k]:.2f}x" if (k := f"batch_{b}") in ours and k in base else "pending"
                      for b in batches]
            lines.append(f"| {task} | {m} | " + " | ".join(cells) + " |")
    return lines + [""] + _trained_on(summary, primary)


def _trained_on(summary: dict, primary: str) -> list[str]:
    """Where the cost table's methods trained, per task: the table's wall times belong to those machines."""
    where = [f"{task}: {display_name(m)} " + ("(machine not recorded)" if names == [UNRECORDED]
                                              else f"on {' + '.join(names)}")
             for task, entry in summary["tasks"].items() for m in _cost_rows(entry, primary)
             if (names := entry.get("train_machines", {}).get(m))]
    return ["Trained on: " + "; ".join(where) + ".", ""] if where else []


def validated_section(summary: dict, primary: str) -> list[str]:
    """The validation protocol's table (`ppsmm.bench.validation`): each trained method at the training step and
    gamma its validation layouts chose, evaluated once on the evaluation seeds, and the primary method's same-seed
    tests against every other row. Empty with validation off."""
    blocks = {t: e["validated"] for t, e in summary["tasks"].items() if e.get("validated")}
    if not blocks:
        return []
    first = next(iter(blocks.values()))
    lines = ["## Validated comparison", "", f"Each trained method at the training step (and, for a steering method, "
             f"the gamma > 0) that did best on {first['validation_episodes']} validation layouts (seeds "
             f"{first['validation_seed_start']}+, none a demo's or an evaluation seed; ties go to fewer steps, "
             "then the smaller gamma), then evaluated once on the evaluation seeds: one rule for every method, "
             "nothing chosen on the evaluation seeds (`ppsmm.bench.validation`). The paper's fixed protocol "
             "(the last step, the bench's gamma) is the main comparison below. An external policy is one "
             "checkpoint, not validated: its row is its one evaluation (steps: its lerobot training step).", "",
             "| task | method | success | steps | gamma | validation success |", "|---|---|---|---|---|---|"]
    for task, block in blocks.items():
        for m, r in block["methods"].items():
            steps = "-" if r["steps"] is None else f"{r['steps']:,}"
            gamma = "-" if r["gamma"] is None else f"{r['gamma']:g}"
            valid = "-" if r["validation_success_rate"] is None else pct(r["validation_success_rate"])
            valid = "not validated (one checkpoint)" if r.get("external") else valid
            lines.append(f"| {task} | {row_title(m, summary['tasks'][task]['methods'].get(m))} | {rate(r)} | {steps} "
                         f"| {gamma} | {valid} |")
    lines.append("")
    for task, block in blocks.items():
        pairs = block.get("paired") or {}
        if pairs:
            said = [f"{m}: {c['only_a']} seeds to {display_name(primary)} alone, {c['only_b']} to {m} alone "
                    f"(one-sided p = {c['p_a_better']:.3g})" for m, c in pairs.items()]
            lines += [f"{task}, {display_name(primary)} seed by seed against each (exact McNemar): "
                      + "; ".join(said) + ".", ""]
    return lines
