"""`summary.json` (machine-readable) and `REPORT.md` (tables, Wilson intervals, figures, commands) from the
ledger. Rewritten after every stage, so a partial benchmark has a partial report that says what is pending."""
from __future__ import annotations

import time
from typing import Any

from ppsmm.bench.machines import (ELSEWHERE, UNKNOWN, UNRECORDED, machines_section, replay_machine_note,
                                  stage_machines, train_machines)
from ppsmm.bench.config import ALL_METHODS, UPPER_BOUND_ROWS, budget_label, diagnostic_owner, run_owner
from ppsmm.checkpoint import atomic_write_bytes, read_json, write_json
from ppsmm.evaluation import paired_comparison
from ppsmm.flops import gflops
from ppsmm.grasp_stages import outcome_order
from ppsmm.plots.budget import budget_curves, outcome_bars
from ppsmm.plots.figures import curve, success_bars

# Authors' reference values (DESIGN.md section 1, from the paper's project page and analysis section).
PAPER = {"success": {"marble": 0.82, "phone": 0.86},
         "cosine": {"ref-base": 0.946, "task-ref": 0.865, "task-base": 0.767, "tuned-base": 0.890}}
ABLATIONS = ("pps", "pps-no-ref", "pps-no-vel", "pps-no-tune")


def _labels(cfg) -> list[str]:
    """Every row label the report may show: the default comparison, the configured methods, the diagnostics."""
    return list(dict.fromkeys([*ALL_METHODS, *cfg.methods, *cfg.robustness]))


def _owner(label: str) -> str:
    """The method whose run a row label uses; a label no longer registered (a plugin not loaded) is its own."""
    try:
        return run_owner(label)
    except KeyError:
        return label


def _is_diagnostic(label: str) -> bool:
    try:
        return diagnostic_owner(label) is not None
    except KeyError:
        return False


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _ci(r: dict) -> str:
    return f"[{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]"


def verdict(task: str, methods: dict[str, dict], paired: dict[str, dict] | None = None) -> list[str]:
    """One computed sentence per task: does PPS beat every other trained method, and do the Wilson intervals
    separate it from the best of them? (The issue's target; the report must say so when it is missed.) With
    `paired` ({method: `paired_comparison(pps, method)`}), a second sentence: the same-seed test against the best
    rival and the base."""
    pps = methods.get("pps")
    rivals = {m: r for m, r in methods.items() if m not in ("pps", "base") and not _is_diagnostic(m)}
    if pps is None:
        return []
    if not rivals:  # nothing to rank PPS against; the same-seed test against the base still says something
        paired_base = _paired_sentence(paired or {}, ["base"])
        return [*paired_base[1:], ""] if paired_base else []
    best = max(rivals, key=lambda m: rivals[m]["success_rate"])
    b = rivals[best]
    if pps["success_rate"] > b["success_rate"]:
        relation = "is separated from" if pps["ci95"][0] > b["ci95"][1] else "overlaps"
        text = (f"PPS leads every other method on {task}; its interval {relation} the next best, "
                f"{best} {_pct(b['success_rate'])} {_ci(b)}.")
    else:
        ahead = sorted((m for m, r in rivals.items() if r["success_rate"] > pps["success_rate"]),
                       key=lambda m: -rivals[m]["success_rate"])
        others = ", ".join(f"{m} {_pct(rivals[m]['success_rate'])} {_ci(rivals[m])}" for m in ahead)
        text = (f"**PPS does not win on {task}**: {_pct(pps['success_rate'])} {_ci(pps)}, "
                + (f"behind {others}." if ahead else f"tied with {best}."))
    return [text, *_paired_sentence(paired or {}, [best, "base"]), ""]


def _paired_sentence(paired: dict[str, dict], against: list[str]) -> list[str]:
    parts = [f"against {m}, PPS alone succeeds on {c['only_a']} seeds and {m} alone on {c['only_b']} "
             f"(p = {c['p_value']:.3g})" for m in against if (c := paired.get(m))]
    if not parts:
        return []
    n = paired[next(m for m in against if m in paired)]["episodes"]
    return ["", f"Paired on the same {n} seeds (exact two-sided McNemar test): " + "; ".join(parts) + "."]


def _episode_rows(bench, task: str, labels: list[str]) -> dict[str, list[dict]]:
    """Each evaluated label's `per_episode` rows, read once per task for every pairing."""
    evals = bench.out / "evals" / task
    return {m: read_json(evals / f"{m}.json")["per_episode"] for m in labels if (evals / f"{m}.json").is_file()}


def _paired(rows: dict[str, list[dict]], against: str, reverse: bool = False) -> dict[str, dict]:
    """`against` and every other label in `rows`, seed by seed: `paired_comparison(against, label)`, or
    `(label, against)` when `reverse`. A label whose evaluation covers other seeds (a rerun with another episode
    count, half redone) is left out until both cover the same."""
    if against not in rows:
        return {}
    out = {}
    for m, r in rows.items():
        if m == against:
            continue
        try:
            out[m] = paired_comparison(r, rows[against]) if reverse else paired_comparison(rows[against], r)
        except ValueError:  # different seeds: not yet comparable
            continue
    return out


def summarize(bench) -> dict[str, Any]:
    records, cfg = bench.ledger.records(), bench.cfg
    results = {name: record["result"] for name, record in records.items()}
    plan = [n for n, _ in bench.plan()]
    summary: dict[str, Any] = {"config": cfg.to_dict(), "base_sha256": bench.base_sha, "tasks": {},
                               "pending": [n for n in plan if n not in results],
                               "errors": dict(bench.errors)}
    summary.update({k: v for k, v in read_json(bench.out / "bench.json").items() if k in ("commit", "command")})
    summary.update(steps_per_stage=cfg.train.steps, batch_size=cfg.train.batch_size, lr=cfg.train.lr,
                   stage_lr=dict(cfg.train.stage_lr), budget_steps=list(cfg.budget_points()),
                   train_bf16=cfg.train.bf16, inference_precision=bench.precision)
    for task in cfg.tasks:
        entry: dict[str, Any] = {"methods": {}, "gamma": {}, "robustness": {}, "alignment": None,
                                 "data": results.get(f"data/{task}")}
        for m in _labels(cfg):
            ev = results.get(f"eval/{task}/{m}")
            if ev is None:
                continue
            row = {k: ev[k] for k in ("success_rate", "ci95", "episodes", "successes")}
            row["outcomes"] = ev.get("outcomes")
            train = results.get(f"train/{task}/{_owner(m)}")
            row["train_seconds"] = train["train_seconds"] if train else (0.0 if m == "base" else None)
            row["trainable_parameters"] = sum(train["parameters"].values()) if train else 0
            lat = results.get(f"latency/{task}/{m}")
            if m == "base":  # the base is timed beside every method; its row shows the time beside PPS (or any)
                lat = results.get(f"latency/{task}/pps") or next(
                    (v for k, v in results.items() if k.startswith(f"latency/{task}/")), None)
            row["chunk_latency_ms"] = ({b: v["p50_ms"] for b, v in lat[m].items()} if lat and m in lat else None)
            row["base_chunk_latency_ms_same_run"] = ({b: v["p50_ms"] for b, v in lat["base"].items()} if lat else None)
            entry["methods"][m] = row
        sweep = {cfg.gamma: results.get(f"eval/{task}/pps"), 0.0: results.get(f"eval/{task}/base")}
        sweep.update({g: results.get(f"eval/{task}/pps-g{g:g}") for g in cfg.gammas if g not in sweep})
        entry["gamma"] = {f"{g:g}": {"success_rate": r["success_rate"], "ci95": r["ci95"], "episodes": r["episodes"]}
                          for g, r in sorted(sweep.items()) if r is not None and g in cfg.gammas}
        for m in cfg.robustness:
            hit, calm = results.get(f"eval/{task}/{m}-perturbed"), results.get(f"eval/{task}/{m}")
            if hit and calm:
                entry["robustness"][m] = {"undisturbed": calm["success_rate"], "perturbed": hit["success_rate"],
                                          "perturbed_ci95": hit["ci95"], "drop": calm["success_rate"] - hit["success_rate"],
                                          "perturb_at": hit["perturb_at"]}
        cosine = {**(results.get(f"alignment/{task}") or {}).get("cosine", {}),
                  **{k: v for k, v in (results.get(f"alignment/{task}/tuned") or {}).get("cosine", {}).items()
                     if k.startswith("tuned")}}
        if cosine:
            entry["alignment"] = {pair: v["mean"] for pair, v in cosine.items()}
            entry["alignment_per_step"] = {pair: v["per_step"] for pair, v in cosine.items()}
        rows = _episode_rows(bench, task, list(entry["methods"]))
        entry["paired"] = _paired(rows, "pps")
        entry["against_base"] = _paired(rows, "base", reverse=True)
        entry["budget"] = _budget(bench, results, task)
        entry["flops_per_step"] = results.get(f"cost/{task}")  # {method: {stage: FLOPs of one training step}}
        entry["upper_bound"] = {row: {k: r[k] for k in ("success_rate", "ci95", "episodes")}
                                for row in UPPER_BOUND_ROWS if (r := results.get(f"upper-bound/{task}/{row}"))}
        picks = results.get(f"first-chunk/{task}")
        entry["first_chunk"] = None if picks is None else {
            "candidates": picks["candidates"],
            "rows": {n: {k: v for k, v in r.items() if k != "per_seed"} for n, r in picks["rows"].items()},
            "outcomes": _first_chunk_outcomes(bench, task, picks, rows)}
        entry["grasps"] = {k.split("/", 2)[2]: _grasp_entry(results, k)
                           for k in plan if k.startswith(f"grasps/{task}/") and k in results}  # plan order
        entry["rebuilt"] = {k.rsplit("/", 1)[1]: r["replayed"] for k, r in results.items()
                            if k.startswith(f"train/{task}/") and r.get("replayed")}
        entry["stages"] = {m: r["stages"] for k, r in results.items() if k.startswith(f"train/{task}/")
                           and "stages" in r for m in [k.rsplit("/", 1)[1]]}
        entry["train_machines"] = {m: train_machines(entry["stages"].get(m), records.get(f"train/{task}/{m}"))
                                   for m in entry["stages"]}
        summary["tasks"][task] = entry
    summary["machines"] = stage_machines(records)
    return summary


def _grasp_entry(results: dict, name: str) -> dict:
    """A grasp stage's counts, and whether its replay ran on its evaluation's machine (`machine`)."""
    grasp = results[name]
    entry = {f: grasp.get(f) for f in ("episodes", "successes", "failures", "identical", "evaluation")}
    entry["replayed"] = grasp.get("replayed", True)  # studies from before the field all replayed
    recorded = results.get(grasp.get("evaluation") or "") or {}
    entry["machine"] = replay_machine_note(recorded.get("machine"), grasp.get("machine"))
    return entry


def _evaluation_of(row: str, gamma: float) -> str:
    """The evaluation label behind a first-chunk row: `pps@<g>` is `pps` at the bench's gamma, `base` at 0 and
    `pps-g<g>` otherwise; a privileged row at the bench's gamma is its upper-bound evaluation; others are their own."""
    name, _, at = row.partition("@")
    if not at:
        return row
    g = float(at)
    if name == "pps":
        return "pps" if g == gamma else "base" if g == 0 else f"pps-g{g:g}"
    return name if g == gamma else row


def _first_chunk_outcomes(bench, task: str, picks: dict,
                          episodes: dict[str, list[dict]]) -> dict[str, dict[str, dict[str, int]]]:
    """`{row: {"right" | "other": {outcome: episodes}}}`: how each closed-loop episode ended, split by whether the
    policy's first chunk on that seed headed for the right object, e.g. whether a failure to lift follows a turn
    away from a wrong first choice or a miss of the right one. `episodes`: the per-episode rows already read
    (`_episode_rows`); the other evaluations are read here. Rows without a per-episode evaluation are left out."""
    right = [picks["candidates"][i] for i in picks["right"]]
    wanted = {row: _evaluation_of(row, bench.cfg.gamma) for row, r in picks["rows"].items() if "per_seed" in r}
    episodes = {**_episode_rows(bench, task, [e for e in set(wanted.values()) if e not in episodes]), **episodes}
    out: dict[str, dict[str, dict[str, int]]] = {}
    for row, r in picks["rows"].items():
        if row not in wanted or wanted[row] not in episodes:
            continue
        ended = {e["seed"]: e.get("outcome") or ("success" if e["success"] else "failure")
                 for e in episodes[wanted[row]]}
        split: dict[str, dict[str, int]] = {"right": {}, "other": {}}
        for i, pick in enumerate(r["per_seed"]):
            outcome = ended.get(bench.cfg.seed_start + i)
            if outcome is not None:
                side = split["right" if pick == right[i] else "other"]
                side[outcome] = side.get(outcome, 0) + 1
        out[row] = split
    return out


def _budget(bench, results: dict, task: str) -> dict[str, dict[str, dict]]:
    """`{label: {step: {success_rate, ci95, episodes, outcomes}}}` of the budget axis (the last step is the final
    model)."""
    out: dict[str, dict[str, dict]] = {}
    for m in bench.cfg.budget_labels():
        for step in bench.cfg.budget_points():
            final = step >= bench.cfg.train.steps
            ev = results.get(f"eval/{task}/{m}" if final else f"eval/{task}/{budget_label(m, step)}")
            if ev is not None:
                point = {k: ev[k] for k in ("success_rate", "ci95", "episodes")}
                out.setdefault(m, {})[str(step)] = {**point, "outcomes": ev.get("outcomes")}
    return out


def _figures(bench, summary: dict) -> list[str]:
    figs, out = [], bench.out / "figures"
    out.mkdir(parents=True, exist_ok=True)
    for task, entry in summary["tasks"].items():
        rows = [{"method": m, **r} for m, r in entry["methods"].items()]
        if rows:
            success_bars(rows, f"{task}: success, {bench.cfg.episodes} episodes, seeds {bench.cfg.seed_start}+",
                         out / f"success-{task}.png")
            figs.append(f"success-{task}")
        if len(entry["gamma"]) >= 2:
            gs = sorted(entry["gamma"], key=float)
            curve([float(g) for g in gs], [entry["gamma"][g] for g in gs], "steering strength gamma",
                  f"{task}: PPS over gamma", out / f"gamma-{task}.png")
            figs.append(f"gamma-{task}")
        series = {m: [(int(s), r) for s, r in points.items()] for m, points in entry["budget"].items()}
        if any(len(points) >= 2 for points in series.values()):
            budget_curves(series, f"{task}: success over training steps, {bench.cfg.episodes} episodes, "
                          f"seeds {bench.cfg.seed_start}+", out / f"budget-{task}.png")
            figs.append(f"budget-{task}")
        ended = _budget_outcomes(entry)
        if len({label.split(" @ ")[1] for label in ended}) >= 2:
            outcome_bars(ended, f"{task}: how the budget axis's episodes ended", out / f"budget-outcomes-{task}.png")
            figs.append(f"budget-outcomes-{task}")
        if entry["grasps"]:
            outcome_bars(_grasp_rows(entry), f"{task}: episodes by how far their grasps got", out / f"grasps-{task}.png")
            figs.append(f"grasps-{task}")
        if entry["robustness"]:
            rows = [{"method": f"{m} (perturbed)", "success_rate": r["perturbed"], "ci95": r["perturbed_ci95"],
                     "episodes": bench.cfg.episodes} for m, r in entry["robustness"].items()]
            success_bars(rows, f"{task}: success under a mid-rollout perturbation", out / f"robustness-{task}.png")
            figs.append(f"robustness-{task}")
    return figs


def _ms(latencies: dict, batch: int, measured: bool = True) -> str:
    value = latencies.get(f"batch_{batch}")
    if value is None:
        return "pending" if measured else "-"
    return f"{value:.0f}"


def _main_table(task: str, entry: dict, batches: tuple[int, ...]) -> list[str]:
    lat_cols = " | ".join(f"chunk ms, batch {b}" for b in batches)
    lines = [f"### {task}", "", f"| method | success | 95% CI | n | train (s) | trainable params | {lat_cols} "
             f"| base ms (same run), batch {' / '.join(map(str, batches))} |",
             "|---|---|---|---|---|---|" + "---|" * len(batches) + "---|"]
    for m, r in entry["methods"].items():
        lat, base_lat = r["chunk_latency_ms"] or {}, r["base_chunk_latency_ms_same_run"] or {}
        train = "-" if r["train_seconds"] is None else f"{r['train_seconds']:.0f}"
        shared = f" ({_owner(m)}'s)" if _owner(m) != m else ""
        timed = not _is_diagnostic(m)  # a diagnostic evaluation: no latency stage of its own
        ms = " | ".join(_ms(lat, b, timed) for b in batches)
        base_ms = " / ".join(_ms(base_lat, b, timed) for b in batches)
        lines.append(f"| {m} | {_pct(r['success_rate'])} | {_ci(r)} | {r['episodes']} | {train}{shared} | "
                     f"{r['trainable_parameters']:,}{shared} | {ms} | {base_ms} |")
    return lines + [""]


def _rebuilt_lines(entry: dict) -> list[str]:
    """One line per run trained again under its recorded key (its weights were not kept): how many of its recorded
    evaluation's episodes the rebuilt weights replay exactly, i.e. whether the recorded rows are theirs, and, where
    they are not, the rebuilt run's own result on the same seeds, paired with the recorded one."""
    lines = []
    for m, r in entry.get("rebuilt", {}).items():
        same = r["identical"] == r["episodes"]
        line = (f"- Rebuilt run `{m}` (trained again under its recorded key): it replays {r['identical']} of "
                f"{r['episodes']} recorded episodes of `{r['evaluation']}` exactly (success, steps, outcome)"
                + ("; the recorded evaluations came from the same weights." if same else
                   "; the recorded evaluations came from other weights" + _machine_clause(r.get("machine")) + "."))
        again, paired = r.get("rebuilt"), r.get("paired")
        if again and paired and not same:
            line += (f" Evaluated on the same seeds the rebuilt weights succeed in {_pct(again['success_rate'])} "
                     f"{_ci(again)} against the recorded {_pct((paired['both'] + paired['only_a']) / r['episodes'])}"
                     f" (recorded alone {paired['only_a']}, rebuilt alone {paired['only_b']}, exact McNemar p = "
                     f"{paired['p_value']:.3g}): the spread of one retraining under the same configuration.")
        lines.append(line)
    return lines + [""] if lines else []


def _machine_clause(note: str | None) -> str:
    """What else a replay's mismatches can mean: nothing on the same machine, the float path on another."""
    return {ELSEWHERE: ", or another machine's floating-point path (the replay ran elsewhere)",
            UNKNOWN: " (or another machine: the recording's machine was not recorded)"}.get(note or "", "")


def _outcome_table(title: str, rows: dict[str, dict[str, int] | None], head: str = "method") -> list[str]:
    """How episodes ended (the task's own labels), one row per `{label: outcome counts}`, e.g. Phone's silent-phone
    lifts (perception) beside its failed lifts (grasping); rows without recorded outcomes are left out."""
    rows = {m: counts for m, counts in rows.items() if counts}
    if not rows:
        return []
    labels = sorted({label for counts in rows.values() for label in counts}, key=outcome_order)
    lines = [title, "", f"| {head} | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for m, counts in rows.items():
        lines.append(f"| {m} | " + " | ".join(str(counts.get(label, 0)) for label in labels) + " |")
    return lines + [""]


def _budget_outcomes(entry: dict) -> dict[str, dict[str, int]]:
    """`{"<method> @ <step>": outcome counts}` of a task's budget axis, method by method, steps in order."""
    return {f"{m} @ {int(s):,}": r["outcomes"] for m, points in entry["budget"].items()
            for s, r in points.items() if r.get("outcomes")}


def _budget_outcome_tables(summary: dict, figs: list[str]) -> list[str]:
    """The budget axis's episodes by how they ended: whether more steps change what a method gets wrong (e.g. the
    right object chosen but grasped less often), which its success column alone does not tell."""
    lines = []
    for task, entry in summary["tasks"].items():
        lines += _outcome_table(f"How {task}'s budget-axis episodes ended:", _budget_outcomes(entry))
        if f"budget-outcomes-{task}" in figs:
            lines += [f"![{task} budget outcomes](figures/budget-outcomes-{task}.png)", ""]
    return lines


def _grasp_rows(entry: dict) -> dict[str, dict[str, int]]:
    """`{row: {"success": n, <grasp stage of a failure>: n, ...}}` of a task's grasp study, in plan order."""
    return {row: {"success": g["successes"], **g["failures"]} for row, g in entry["grasps"].items()}


def _grasp_section(summary: dict, figs: list[str]) -> list[str]:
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
        lines += _outcome_table(f"How {task}'s episodes went, grasp by grasp:", _grasp_rows(entry), head="row")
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


def _against_base_table(task: str, entry: dict) -> list[str]:
    """Seed by seed against the blind base: which of its successes a method keeps and which of its failures it
    turns. Steering adds to the base's field, so it tends to keep; a method that replaces the base tends to turn."""
    rows = entry.get("against_base") or {}
    if not rows:
        return []
    first = next(iter(rows.values()))
    wins, losses = first["both"] + first["only_b"], first["only_a"] + first["neither"]
    lines = [f"Against the base on {task}, seed by seed (the base succeeds on {wins} of {first['episodes']} "
             "seeds; p: exact two-sided McNemar test):", "",
             f"| method | base's {wins} successes kept | base's {losses} failures turned to success | p |",
             "|---|---|---|---|"]
    lines += [f"| {m} | {c['both']} | {c['only_a']} | {c['p_value']:.3g} |" for m, c in rows.items()]
    return lines + [""]


def render(bench, summary: dict, figs: list[str]) -> str:
    cfg = bench.cfg
    info = read_json(bench.out / "bench.json")
    pending = summary["pending"]
    done = len(bench.plan()) - len(pending)
    more = f" and {len(pending) - 12} more" if len(pending) > 12 else ""
    lines = ["# ppsmm benchmark report", "",
             f"Cross-modality comparison on {', '.join(cfg.tasks)}: the frozen RGB-only base, PPS and its ablations, "
             "and the baselines, each trained on the same demos with the same budget and evaluated on the same seeds.",
             "", f"- Command: `{info.get('command')}`", f"- Started at commit `{info.get('commit')}`; every stage "
             f"records the commit it ran at (`stages/*.json`, `evals/*/*.json`). Report written "
             f"{time.strftime('%Y-%m-%d %H:%M')}.",
             f"- Base: sha256 `{bench.base_sha[:16]}...`; demos: {cfg.demos} per task (seeds 0..{cfg.demos - 1}); "
             f"evaluation: {cfg.episodes} episodes, episode i uses seed {cfg.seed_start} + i for every method.",
             f"- Budget per trained stage: {cfg.train.steps} steps, batch {cfg.train.batch_size}, peak lr "
             f"{cfg.train.lr}{_stage_lr_text(cfg.train.stage_lr)} (DSRL caps its own steps; each run's stages as "
             f"trained are under \"Training budget\"); proxy {cfg.proxy.expert.width} wide x "
             f"{cfg.proxy.expert.depth} layers; gamma {cfg.gamma}; training in {'bf16' if cfg.train.bf16 else 'fp32'}, "
             f"inference in {bench.precision} (bf16 only where the CPU computes it natively).",
             f"- Stages finished: {done} of {len(bench.plan())}."
             + (f" Pending: {', '.join(pending[:12])}{more}." if pending else ""), ""]
    if summary["errors"]:
        lines += ["**Failed stages (retried on the next run):**", ""]
        lines += [f"- `{name}`: {msg}" for name, msg in summary["errors"].items()] + [""]
    lines += ["## Main comparison", "", "Success with Wilson 95% intervals; training wall time of all of a method's "
              "stages; chunk latency p50 (10 denoising steps, 2 threads) measured beside the base in the same "
              "process. `pps-no-ref` uses PPS's trained proxies (its training is identical); `pps-no-tune` adopts PPS's "
              "reference (the same stage 1) and counts its training time as its own; `task-proxy` is a diagnostic, "
              "not a method: PPS's task proxy sampled on its own, which tells a proxy that cannot do the task from "
              "steering that does not transfer what it can do.", ""]
    for task, entry in summary["tasks"].items():
        lines += _main_table(task, entry, cfg.latency_batches) + verdict(task, entry["methods"], entry.get("paired"))
        if f"success-{task}" in figs:
            lines += [f"![{task} success](figures/success-{task}.png)", ""]
        outcomes = {m: r.get("outcomes") for m, r in entry["methods"].items()}
        lines += (_rebuilt_lines(entry) + _outcome_table(f"How {task} episodes ended:", outcomes)
                  + _against_base_table(task, entry))
    lines += ["Paper reference (authors, their tasks): PPS about 82% on Marble and 86% on Phone.", ""]
    lines += _gamma_section(summary, figs) + _ablation_section(summary) + _budget_section(bench, summary, figs)
    lines += _grasp_section(summary, figs) + _robustness_section(summary, figs)
    lines += _upper_bound_section(bench, summary)
    lines += _alignment_section(bench, summary) + _cost_section(summary, cfg.latency_batches)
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


def _gamma_section(summary: dict, figs: list[str]) -> list[str]:
    lines = ["## Steering strength", "", "gamma = 0 is the base sampler bit for bit (tests/test_pps.py), so its "
             "row is the base's evaluation.", "", "| task | " + " | ".join(["gamma"]) + " | success | 95% CI |",
             "|---|---|---|---|"]
    for task, entry in summary["tasks"].items():
        for g, r in sorted(entry["gamma"].items(), key=lambda kv: float(kv[0])):
            lines.append(f"| {task} | {g} | {_pct(r['success_rate'])} | {_ci(r)} |")
    lines.append("")
    for task in summary["tasks"]:
        if f"gamma-{task}" in figs:
            lines += [f"![{task} gamma](figures/gamma-{task}.png)", ""]
    return lines


def _ablation_section(summary: dict) -> list[str]:
    lines = ["## Ablations", "", "Paper (their sim tasks): PPS 64%, without ref 55%, without vel 50%, without tune 48%.",
             "", "| task | " + " | ".join(ABLATIONS) + " |", "|---|" + "---|" * len(ABLATIONS)]
    for task, entry in summary["tasks"].items():
        cells = [(f"{_pct(entry['methods'][m]['success_rate'])} {_ci(entry['methods'][m])}"
                  if m in entry["methods"] else "pending") for m in ABLATIONS]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines + [""]


def _stage_lr_text(stage_lr) -> str:
    return "".join(f", {stage} stage {lr:g}" for stage, lr in sorted(stage_lr.items()))


def _budget_section(bench, summary: dict, figs: list[str]) -> list[str]:
    cfg, points = bench.cfg, bench.cfg.budget_points()
    lines = ["## Training budget", "", "Steps and peak learning rate of every trained stage, as each run recorded "
             "them.", "", "| task | method | stage | steps | peak lr |", "|---|---|---|---|---|"]
    for task, entry in summary["tasks"].items():
        for m, stages in entry["stages"].items():
            for stage, b in stages.items():
                lr = "-" if b.get("lr") is None else f"{b['lr']:g}"
                lines.append(f"| {task} | {m} | {stage} | {b.get('steps')} | {lr} |")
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
            cells = [f"{_pct(got[str(s)]['success_rate'])} {_ci(got[str(s)])}" if str(s) in got else "pending"
                     for s in points]
            lines.append(f"| {task} | {m} | " + " | ".join(cells) + " |")
    lines.append("")
    for task in summary["tasks"]:
        if f"budget-{task}" in figs:
            lines += [f"![{task} budget](figures/budget-{task}.png)", ""]
    lines += _budget_outcome_tables(summary, figs)
    return lines


def _robustness_section(summary: dict, figs: list[str]) -> list[str]:
    lines = ["## Robustness", "", "The task's perturbation (the target object displaced or knocked away) applied once "
             "at a fixed step, on the same seeds as the undisturbed runs. `task-proxy` (PPS's task proxy alone, a "
             "diagnostic) tells whether a steered variant's drop comes from the proxy or from the combination.", "",
             "| task | method | undisturbed | perturbed | 95% CI | change | step |", "|---|---|---|---|---|---|---|"]
    for task, entry in summary["tasks"].items():
        for m, r in entry["robustness"].items():
            lines.append(f"| {task} | {m} | {_pct(r['undisturbed'])} | {_pct(r['perturbed'])} | "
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


def _upper_bound_section(bench, summary: dict) -> list[str]:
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
            share = _pct(picks["rows"][row]["right_share"]) if picks else "pending"
            loop = _closed_loop_of(entry, row, bench.cfg.gamma)
            lines.append(f"| {task} | {row} | {share} | "
                         + (f"{_pct(loop['success_rate'])} {_ci(loop)}" if loop else "n/a") + " |")
    lines.append("")
    for task, entry in summary["tasks"].items():
        split = (entry.get("first_chunk") or {}).get("outcomes") or {}
        rows = {f"{row}, first chunk {'right' if side == 'right' else 'elsewhere'} ({sum(c.values())})": c
                for row, sides in split.items() for side, c in sides.items() if c}
        lines += _outcome_table(f"How {task}'s episodes ended, by where the first chunk headed (seeds in brackets):",
                                rows, head="policy")
    return lines


def _alignment_section(bench, summary: dict) -> list[str]:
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


def _cost_section(summary: dict, batches: tuple[int, ...]) -> list[str]:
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


def write_report(bench) -> dict:
    summary = summarize(bench)
    figs = _figures(bench, summary)
    write_json(bench.out / "summary.json", summary)
    atomic_write_bytes(bench.out / "REPORT.md", render(bench, summary, figs).encode())
    return summary
