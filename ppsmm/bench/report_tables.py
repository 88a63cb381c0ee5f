"""Markdown pieces of the bench report that describe one task from its `summary.json` entry: the main table
and its verdict, outcome tables (how episodes ended), seed-by-seed tables against the base, rebuilt-run lines."""
from __future__ import annotations

from ppsmm.bench.machines import ELSEWHERE, UNKNOWN
from ppsmm.bench.summary import is_diagnostic, owner_of
from ppsmm.grasp_stages import outcome_order
from ppsmm.methods.comparison import PRIMARY, display_name


def pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def ci(r: dict) -> str:
    return f"[{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]"


def rate(r: dict | None) -> str:
    """`41% [32, 51]`: a success rate and its Wilson interval, or `pending` for a row not yet measured."""
    return "pending" if r is None else f"{pct(r['success_rate'])} {ci(r)}"


def separated(low: dict, high: dict) -> bool:
    """Do the Wilson intervals separate `high` above `low`?"""
    return high["ci95"][0] > low["ci95"][1]


def best_gamma(entry: dict) -> tuple[str, dict] | None:
    """The steered (gamma > 0) point of a task's gamma sweep with the highest success, or None before any."""
    steered = {g: r for g, r in entry["gamma"].items() if float(g) > 0}
    return max(steered.items(), key=lambda kv: kv[1]["success_rate"]) if steered else None


def verdict(task: str, methods: dict[str, dict], paired: dict[str, dict] | None = None,
            primary: str = PRIMARY) -> list[str]:
    """One computed sentence per task: does the primary method (PPS by default) beat every other trained method,
    and do the Wilson intervals separate it from the best of them? (The issue's target; the report must say so when
    it is missed.) With `paired` ({method: `paired_comparison(primary, method)`}), a second sentence: the same-seed
    test against the best rival and the base."""
    pps, name = methods.get(primary), display_name(primary)
    rivals = {m: r for m, r in methods.items() if m not in (primary, "base") and not is_diagnostic(m)}
    if pps is None:
        return []
    if not rivals:  # nothing to rank it against; the same-seed test against the base still says something
        paired_base = _paired_sentence(paired or {}, ["base"], name)
        return [*paired_base[1:], ""] if paired_base else []
    best = max(rivals, key=lambda m: rivals[m]["success_rate"])
    b = rivals[best]
    if pps["success_rate"] > b["success_rate"]:
        relation = "is separated from" if separated(b, pps) else "overlaps"
        text = (f"{name} leads every other method on {task}; its interval {relation} the next best, "
                f"{best} {rate(b)}.")
    else:
        ahead = sorted((m for m, r in rivals.items() if r["success_rate"] > pps["success_rate"]),
                       key=lambda m: -rivals[m]["success_rate"])
        others = ", ".join(f"{m} {rate(rivals[m])}" for m in ahead)
        text = (f"**{name} does not win on {task}**: {rate(pps)}, "
                + (f"behind {others}." if ahead else f"tied with {best}."))
    return [text, *_paired_sentence(paired or {}, [best, "base"], name), ""]


def _paired_sentence(paired: dict[str, dict], against: list[str], name: str) -> list[str]:
    parts = [f"against {m}, {name} alone succeeds on {c['only_a']} seeds and {m} alone on {c['only_b']} "
             f"(p = {c['p_value']:.3g})" for m in against if (c := paired.get(m))]
    if not parts:
        return []
    n = paired[next(m for m in against if m in paired)]["episodes"]
    return ["", f"Paired on the same {n} seeds (exact two-sided McNemar test): " + "; ".join(parts) + "."]


def _ms(latencies: dict, batch: int, measured: bool = True) -> str:
    value = latencies.get(f"batch_{batch}")
    if value is None:
        return "pending" if measured else "-"
    return f"{value:.0f}"


def main_table(task: str, entry: dict, batches: tuple[int, ...]) -> list[str]:
    lat_cols = " | ".join(f"chunk ms, batch {b}" for b in batches)
    lines = [f"### {task}", "", f"| method | success | 95% CI | n | train (s) | trainable params | {lat_cols} "
             f"| base ms (same run), batch {' / '.join(map(str, batches))} |",
             "|---|---|---|---|---|---|" + "---|" * len(batches) + "---|"]
    for m, r in entry["methods"].items():
        lat, base_lat = r["chunk_latency_ms"] or {}, r["base_chunk_latency_ms_same_run"] or {}
        train = "-" if r["train_seconds"] is None else f"{r['train_seconds']:.0f}"
        train = external_train(r["external"]) if r.get("external") else train
        shared = f" ({owner_of(m)}'s)" if owner_of(m) != m else ""
        timed = not is_diagnostic(m) and not r.get("external")  # a diagnostic, an external policy: no latency stage
        ms = " | ".join(_ms(lat, b, timed) for b in batches)
        base_ms = " / ".join(_ms(base_lat, b, timed) for b in batches)
        lines.append(f"| {row_title(m, r)} | {pct(r['success_rate'])} | {ci(r)} | {r['episodes']} | {train}{shared} | "
                     f"{r['trainable_parameters']:,}{shared} | {ms} | {base_ms} |")
    return lines + [""]


def row_title(m: str, r: dict | None) -> str:
    """A row's label in the report's tables: an external policy's says what it is (`act (external: lerobot act)`)."""
    own = (r or {}).get("external")
    return f"{m} (external: {own['kind']} {own['type']})" if isinstance(own, dict) else m


def external_train(own: dict) -> str:
    """An external policy's training cell: its wall time is unknown (lerobot records none), its step where known."""
    step = own["training"]["step"]
    return "unknown" + ("" if step is None else f" (step {step:,})")


def _training_text(t: dict) -> str:
    """`saved at step 2 of 2, batch 2, dataset ppsmm/phone`: what lerobot-train recorded of a training."""
    of = f" of {t['steps']:,}" if t["steps"] else ""
    parts = [] if t["step"] is None else [f"saved at step {t['step']:,}{of}"]
    parts += [] if t["batch_size"] is None else [f"batch {t['batch_size']}"]
    parts += [] if t["dataset"] is None else [f"dataset `{t['dataset']}`"]
    return ", ".join(parts) or "lerobot recorded no training state beside it"


def external_lines(summary: dict) -> list[str]:
    """One line per external policy (`ppsmm.bench.extra_policies`): its checkpoint and what lerobot-train recorded
    of its training, and that it is evaluated as it is, not validated and not timed."""
    lines = []
    for task, entry in summary["tasks"].items():
        for m, r in entry["methods"].items():
            if not r.get("external"):
                continue
            own = r["external"]
            lines.append(f"- `{m}` on {task}: an external {own['kind']} `{own['type']}` policy, `{own['spec']}` "
                         f"(fingerprint `{own['fingerprint'][:12]}`), trained outside the bench "
                         f"({_training_text(own['training'])}); training time unknown (lerobot records none in a "
                         "checkpoint).")
    if not lines:
        return []
    return ["External policies: checkpoints trained outside the bench (`--extra-policies`), each evaluated once "
            "on the evaluation seeds through its own pre- and post-processors; nothing is chosen for them on "
            "validation layouts, so the same evaluation is their row in the validated comparison, and they have "
            "no latency or cost rows.", "", *lines, ""]


def _same_replay_clause(r: dict) -> str:
    """Every episode replayed alike: the same weights, unless the fingerprints say otherwise or every episode is a
    failure (weights that differ can end those alike)."""
    if r.get("weights_differ"):
        return ("; the rebuilt weights are not the recorded run's (their fingerprints differ), yet they end every one "
                "of these episodes alike.")
    if (r.get("rebuilt") or {}).get("successes") == 0:
        return ("; all of them failures, which weights that differ can end alike too, so this does not show the same "
                "weights.")
    return "; the recorded evaluations came from the same weights."


def rebuilt_lines(entry: dict) -> list[str]:
    """One line per run trained again under its recorded key (its weights were not kept): how many of its recorded
    evaluation's episodes the rebuilt weights replay exactly, i.e. whether the recorded rows are theirs, and, where
    they are not, the rebuilt run's own result on the same seeds, paired with the recorded one."""
    lines = []
    for m, r in entry.get("rebuilt", {}).items():
        if "identical" not in r:  # not replayed: `runner.Bench.train` skips it where the fingerprints match
            lines.append(f"- Rebuilt run `{m}` (trained again under its recorded key, fingerprint "
                         f"`{(r['weights'] or '')[:12]}`): " + (
                             "its weights are, tensor for tensor, those that made the recorded evaluation, so the "
                             "recorded rows are theirs without a replay." if r["weights_differ"] is False else
                             "not replayed, and its weights cannot be shown to be those that made the recorded "
                             "evaluation."))
            continue
        same = r["identical"] == r["episodes"]
        line = (f"- Rebuilt run `{m}` (trained again under its recorded key): it replays {r['identical']} of "
                f"{r['episodes']} recorded episodes of `{r['evaluation']}` exactly (success, steps, outcome)"
                + (_same_replay_clause(r) if same else
                   "; the recorded evaluations came from other weights" + _machine_clause(r.get("machine")) + "."))
        again, paired = r.get("rebuilt"), r.get("paired")
        if again and paired and not same:
            line += (f" Evaluated on the same seeds the rebuilt weights succeed in {pct(again['success_rate'])} "
                     f"{ci(again)} against the recorded {pct((paired['both'] + paired['only_a']) / r['episodes'])}"
                     f" (recorded alone {paired['only_a']}, rebuilt alone {paired['only_b']}, exact McNemar p = "
                     f"{paired['p_value']:.3g}): the spread of one retraining under the same configuration.")
        lines.append(line)
    return lines + [""] if lines else []


def _machine_clause(note: str | None) -> str:
    """What else a replay's mismatches can mean: nothing on the same machine, the float path on another."""
    return {ELSEWHERE: ", or another machine's floating-point path (the replay ran elsewhere)",
            UNKNOWN: " (or another machine: the recording's machine was not recorded)"}.get(note or "", "")


def outcome_table(title: str, rows: dict[str, dict[str, int] | None], head: str = "method") -> list[str]:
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


def budget_outcomes(entry: dict) -> dict[str, dict[str, int]]:
    """`{"<method> @ <step>": outcome counts}` of a task's budget axis, method by method, steps in order."""
    return {f"{m} @ {int(s):,}": r["outcomes"] for m, points in entry["budget"].items()
            for s, r in points.items() if r.get("outcomes")}


def grasp_rows(entry: dict) -> dict[str, dict[str, int]]:
    """`{row: {"success": n, <grasp stage of a failure>: n, ...}}` of a task's grasp study, in plan order."""
    return {row: {"success": g["successes"], **g["failures"]} for row, g in entry["grasps"].items()}


def against_base_table(task: str, entry: dict) -> list[str]:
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
