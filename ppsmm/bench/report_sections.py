"""The bench report's sections after the main comparison, each a list of markdown lines read off the summary:
steering strength, ablations, the training budget and its axis, grasps, robustness, the upper bound and first-chunk
picks, velocity alignment, cost."""
from __future__ import annotations

from ppsmm.bench.machines import UNRECORDED
from ppsmm.bench.report_tables import budget_outcomes, ci, grasp_rows, outcome_table, pct, rate
from ppsmm.flops import gflops

# Authors' reference values (docs/design.md section 1, from the paper's project page and analysis section).
PAPER = {"success": {"marble": 0.82, "phone": 0.86},
         "cosine": {"ref-base": 0.946, "task-ref": 0.865, "task-base": 0.767, "tuned-base": 0.890}}


ABLATIONS = ("pps", "pps-no-ref", "pps-no-vel", "pps-no-tune")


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
    lines = ["## Ablations", "", "Paper (their sim tasks): PPS 64%, without ref 55%, without vel 50%, without tune 48%.",
             "", "| task | " + " | ".join(ABLATIONS) + " |", "|---|" + "---|" * len(ABLATIONS)]
    for task, entry in summary["tasks"].items():
        cells = [rate(entry["methods"].get(m)) for m in ABLATIONS]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines + [""]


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


def _closed_loop_of(entry: dict, row: str, gamma: float) -> dict | None:
    """The closed-loop evaluation behind a first-chunk row, if the bench ran one."""
    if row.startswith("pps@"):
        return entry["gamma"].get(row[4:])
    if row.startswith("pps-privileged"):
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


def cost_section(summary: dict, batches: tuple[int, ...]) -> list[str]:
    lines = ["## Cost", "", "Training wall time of all stages (on the machines named under the table: wall times "
             "compare only within one machine, FLOPs everywhere), FLOPs of one training "
             "step of each stage (forward and backward, matrix products, convolutions and attention, counted by "
             "PyTorch's `FlopCounterMode`; the same batch for every method), and PPS's chunk latency over the "
             "base's, measured side by side.", "",
             "| task | PPS train (s) | LoRA-MM train (s) | LoRA-MM / PPS | PPS step (per stage) | LoRA-MM step | "
             + " | ".join(f"PPS / base chunk, batch {b}" for b in batches) + " |",
             "|---|---|---|---|---|---|" + "---|" * len(batches)]
    for task, entry in summary["tasks"].items():
        pps, lora = entry["methods"].get("pps"), entry["methods"].get("lora-mm")
        cells = [f"{pps['train_seconds']:.0f}" if pps and pps["train_seconds"] else "pending",
                 f"{lora['train_seconds']:.0f}" if lora and lora["train_seconds"] else "pending",
                 f"{lora['train_seconds'] / pps['train_seconds']:.2f}x" if pps and lora and pps["train_seconds"]
                 and lora["train_seconds"] else "pending"]
        flops = entry.get("flops_per_step") or {}
        for method in ("pps", "lora-mm"):
            stages = flops.get(method)
            cells.append(", ".join(f"{stage} {gflops(n)}" for stage, n in stages.items()) if stages else "pending")
        for b in batches:
            mine, base = (pps or {}).get("chunk_latency_ms") or {}, (pps or {}).get("base_chunk_latency_ms_same_run") or {}
            key = f"batch_{b}"
            cells.append(f"{mine[key] / base[key]:.2f}x" if key in mine and key in base else "pending")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines + [""] + _trained_on(summary)


def _trained_on(summary: dict) -> list[str]:
    """Where PPS's and LoRA-MM's training steps ran, per task: the table's wall times belong to those machines."""
    where = [f"{task}: {label} " + ("(machine not recorded)" if names == [UNRECORDED] else f"on {' + '.join(names)}")
             for task, entry in summary["tasks"].items()
             for m, label in (("pps", "PPS"), ("lora-mm", "LoRA-MM"))
             if (names := entry.get("train_machines", {}).get(m))]
    return ["Trained on: " + "; ".join(where) + ".", ""] if where else []
