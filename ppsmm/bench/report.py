"""`summary.json` (machine-readable) and `REPORT.md` (tables, Wilson intervals, figures, commands) from the
ledger. Rewritten after every stage, so a partial benchmark has a partial report that says what is pending."""
from __future__ import annotations

import time

from ppsmm.bench.machines import machines_section
from ppsmm.bench.contrib import sections_of
from ppsmm.bench.report_glance import glance_table
from ppsmm.bench.plan import bench_plan
from ppsmm.bench.report_sections import (budget_section, cost_section, grasp_section, robustness_section,
                                         stage_lr_text, validated_section)
from ppsmm.bench.report_tables import (against_base_table, budget_outcomes, external_lines, grasp_rows, main_table,
                                       outcome_table, rebuilt_lines, verdict)
from ppsmm.bench.summary import summarize
from ppsmm.checkpoint import atomic_write_bytes, read_json, write_json
from ppsmm.plots.budget import budget_curves, outcome_bars
from ppsmm.plots.figures import success_bars


def _commits_text(summary: dict) -> str:
    """`: 40 at abc1234, 3 at def5678` when the stages ran at more than one commit (their keys agreed)."""
    commits = summary.get("stage_commits") or {}
    if len(commits) < 2:
        return ""
    return ": " + ", ".join(f"{n} at `{c[:7]}`" for c, n in commits.items())


def render(bench, summary: dict, figs: list[str]) -> str:
    cfg = bench.cfg
    info = read_json(bench.out / "bench.json")
    pending = summary["pending"]
    planned = len(bench_plan(bench))
    done = planned - len(pending)
    more = f" and {len(pending) - 12} more" if len(pending) > 12 else ""
    lines = ["# ppsmm benchmark report", "",
             f"Cross-modality comparison on {', '.join(cfg.tasks)}: the frozen RGB-only base, PPS and its ablations, "
             "and the baselines, each trained on the same demos with the same budget and evaluated on the same seeds.",
             "", f"- Command: `{info.get('command')}`", f"- Started at commit `{info.get('commit')}`; every stage "
             f"records the commit it ran at (`stages/*.json`, `evals/*/*.json`){_commits_text(summary)}. Report written "
             f"{time.strftime('%Y-%m-%d %H:%M')}.",
             f"- Base: sha256 `{bench.base_sha[:16]}...`; demos: {cfg.demos} per task (seeds 0..{cfg.demos - 1}); "
             f"evaluation: {cfg.episodes} episodes, episode i uses seed {cfg.seed_start} + i for every method.",
             f"- Budget per trained stage: {cfg.train.steps} steps, batch {cfg.train.batch_size}, peak lr "
             f"{cfg.train.lr}{stage_lr_text(cfg.train.stage_lr)} (DSRL caps its own steps; each run's stages as "
             f"trained are under \"Training budget\"); proxy {cfg.proxy.expert.width} wide x "
             f"{cfg.proxy.expert.depth} layers; gamma {cfg.gamma}"
             f"{'' if cfg.steering_schedule == 'constant' else ' (schedule ' + cfg.steering_schedule + ')'}; training in {'bf16' if cfg.train.bf16 else 'fp32'}, "
             f"inference in {bench.precision} (`--precision`, fp32 by default).",
             f"- Stages finished: {done} of {planned}."
             + (f" Pending: {', '.join(pending[:12])}{more}." if pending else ""), ""]
    if summary["errors"]:
        lines += ["**Failed stages (retried on the next run):**", ""]
        lines += [f"- `{name}`: {msg}" for name, msg in summary["errors"].items()] + [""]
    validated = any((e.get("validated") or {}).get("methods") for e in summary["tasks"].values())
    lines += ["## At a glance", "", f"Success with Wilson 95% intervals, {cfg.episodes} episodes per method (the "
              "best trained method of each column in bold; the rows' details below)"
              + ("; *validated*: at the training step and gamma each method's validation layouts chose (in "
                 "brackets), the main comparison; *paper protocol*: the last step at the bench's gamma."
                 if validated else "."), "",
              *glance_table(summary, cfg.gamma, cfg.primary_method()), ""]
    lines += validated_section(summary, cfg.primary_method() or "base")
    lines += ["## Main comparison", "", "The paper's fixed protocol (the last training step, the bench's gamma). "
              "Success with Wilson 95% intervals; training wall time of all of a method's "
              "stages; chunk latency p50 (10 denoising steps, 2 threads) measured beside the base in the same "
              "process. `pps-no-ref` uses PPS's trained proxies (its training is identical); `pps-no-tune` adopts PPS's "
              "reference (the same stage 1) and counts its training time as its own; `task-proxy` is a diagnostic, "
              "not a method: PPS's task proxy sampled on its own, which tells a proxy that cannot do the task from "
              "steering that does not transfer what it can do.", "", *external_lines(summary)]
    for task, entry in summary["tasks"].items():
        lines += main_table(task, entry, cfg.latency_batches) + verdict(task, entry["methods"], entry.get("paired"),
                                                                         cfg.primary_method())
        if f"success-{task}" in figs:
            lines += [f"![{task} success](figures/success-{task}.png)", ""]
        outcomes = {m: r.get("outcomes") for m, r in entry["methods"].items()}
        lines += (rebuilt_lines(entry) + outcome_table(f"How {task} episodes ended:", outcomes)
                  + against_base_table(task, entry))
    lines += _method_sections(bench, summary, "results") + budget_section(bench, summary, figs)
    lines += grasp_section(summary, figs) + robustness_section(summary, figs)
    lines += _method_sections(bench, summary, "studies")
    lines += cost_section(summary, cfg.latency_batches, cfg.primary_method() or "base")
    lines += machines_section(summary.get("machines", {}))
    lines += ["## Reproduce", "", "```", info.get("command", "ppsmm bench"), "```",
              "Rerunning the same command continues where it stopped; finished stages (datasets, trained runs, "
              "evaluations) are reused while their configuration is unchanged (`stages/*.json` hold the keys). "
              "On 2 cores, two processes share the work: the same command with `--only train/` in one and "
              "`--only data/,eval/,alignment/,upper-bound/,first-chunk/,cost/` in the other, each with `OMP_NUM_THREADS=1` (latency stages: "
              "`--only latency/` while nothing else runs). A folder holding only the committed records (`stages/`, "
              "`evals/`, `figures/`, `bench.json`) continues too: a recorded stage whose dataset or run is missing "
              "is rebuilt under the same key first.", ""]
    return "\n".join(lines)


def _method_sections(bench, summary: dict, position: str) -> list[str]:
    """The report sections the main table's methods contribute at `position` (`ppsmm.bench.contrib`)."""
    figures = bench.out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    return [line for section in sections_of(tuple(bench.cfg.methods), position)
            for line in section.render(bench, summary, figures)]


def _figures(bench, summary: dict) -> list[str]:
    figs, out = [], bench.out / "figures"
    out.mkdir(parents=True, exist_ok=True)
    for task, entry in summary["tasks"].items():
        rows = [{"method": m, **r} for m, r in entry["methods"].items()]
        if rows:
            success_bars(rows, f"{task}: success, {bench.cfg.episodes} episodes, seeds {bench.cfg.seed_start}+",
                         out / f"success-{task}.png")
            figs.append(f"success-{task}")
        series = {m: [(int(s), r) for s, r in points.items()] for m, points in entry["budget"].items()}
        if any(len(points) >= 2 for points in series.values()):
            budget_curves(series, f"{task}: success over training steps, {bench.cfg.episodes} episodes, "
                          f"seeds {bench.cfg.seed_start}+", out / f"budget-{task}.png")
            figs.append(f"budget-{task}")
        ended = budget_outcomes(entry)
        if len({label.split(" @ ")[1] for label in ended}) >= 2:
            outcome_bars(ended, f"{task}: how the budget axis's episodes ended", out / f"budget-outcomes-{task}.png")
            figs.append(f"budget-outcomes-{task}")
        if entry["grasps"]:
            outcome_bars(grasp_rows(entry), f"{task}: episodes by how far their grasps got", out / f"grasps-{task}.png")
            figs.append(f"grasps-{task}")
        if entry["robustness"]:
            rows = [{"method": f"{m} (perturbed)", "success_rate": r["perturbed"], "ci95": r["perturbed_ci95"],
                     "episodes": bench.cfg.episodes} for m, r in entry["robustness"].items()]
            success_bars(rows, f"{task}: success under a mid-rollout perturbation", out / f"robustness-{task}.png")
            figs.append(f"robustness-{task}")
    return figs


def write_report(bench) -> dict:
    summary = summarize(bench)
    figs = _figures(bench, summary)
    write_json(bench.out / "summary.json", summary)
    atomic_write_bytes(bench.out / "REPORT.md", render(bench, summary, figs).encode())
    return summary
