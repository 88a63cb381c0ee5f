"""The report's "What limits PPS" section: the factors of PPS's success side by side, per task, each read off a
row the bench already measured on the same seeds, and one computed sentence per factor.

PPS succeeds when its task proxy knows what to do, steering carries that into the base's field, and the base's own
field does not outweigh it at the chosen gamma (paper Sec. 4). The bench measures each apart: the task proxy
sampled alone, PPS steered by a privileged task proxy (the upper bound), the gamma sweep, and the best baseline
trained on the same demos. Nothing here is measured anew; a factor not yet measured is "pending"."""
from __future__ import annotations

from ppsmm.bench.report_tables import best_gamma, pct, rate, separated
from ppsmm.bench.summary import is_diagnostic
from ppsmm.methods.comparison import ABLATIONS

SIGNIFICANT = 0.05  # the exact McNemar p below which the report reads a same-seed difference as one


def best_baseline(methods: dict[str, dict]) -> str | None:
    """The most successful trained method that is neither PPS, one of its ablations, the base nor a diagnostic."""
    rivals = [m for m in methods if m not in ABLATIONS and m != "base" and not is_diagnostic(m)]
    return max(rivals, key=lambda m: methods[m]["success_rate"]) if rivals else None


def _first_chunk(entry: dict, row: str) -> str:
    share = ((entry.get("first_chunk") or {}).get("rows") or {}).get(row)
    return "" if share is None else f" (first chunk {pct(share['right_share'])})"


def _steering_sentence(task: str, gamma: float, pps: dict, privileged: dict | None, best: dict | None) -> str | None:
    """What the privileged task proxy says of the steering: it lifts PPS clear of the learned one (the task proxy
    is the limit), it does not even reach the best baseline (the steering at this gamma is), or PPS is already
    within its interval."""
    if privileged is None:
        return None
    if separated(pps, privileged):
        return (f"Steering is not the limit on {task}: steered by a privileged task proxy PPS succeeds in "
                f"{rate(privileged)} at gamma {gamma:g}, against {rate(pps)} with its learned one (intervals "
                "apart), so the learned task proxy is what PPS lacks.")
    if best is not None and not separated(best, privileged):
        return (f"Steering limits PPS on {task} at gamma {gamma:g}: even a privileged task proxy reaches only "
                f"{rate(privileged)} (the learned one {rate(pps)}; the best baseline {rate(best)}), so at this "
                "gamma the base's own field outweighs whatever the task proxy knows.")
    return (f"PPS with its learned task proxy, {rate(pps)}, is within the interval of PPS steered by a privileged "
            f"one, {rate(privileged)}, at gamma {gamma:g}: neither the task proxy nor the steering holds it back.")


def _proxy_sentences(task: str, entry: dict, pps: dict, proxy: dict | None, best: str | None) -> list[str]:
    if proxy is None:
        return []
    methods, out = entry["methods"], []
    pair = entry["paired"].get("task-proxy")
    paired = (f" (paired: PPS alone on {pair['only_a']} seeds, the task proxy alone on {pair['only_b']}, exact "
              f"McNemar p = {pair['p_value']:.2g})" if pair else "")
    significant = pair is not None and pair["p_value"] < SIGNIFICANT
    if proxy["success_rate"] > pps["success_rate"]:
        why = (": mixing in the base's field keeps part of the base's choice" if significant
               else ", a gap these seeds do not separate")
        out.append(f"PPS is below its own task proxy sampled alone, {rate(pps)} against {rate(proxy)}{paired}{why}.")
    else:
        out.append(f"PPS reaches its own task proxy's rate or more, {rate(pps)} against {rate(proxy)}{paired}.")
    if best is not None:
        b = methods[best]
        if proxy["success_rate"] < b["success_rate"]:
            gap = (f"with intervals apart: on the same demos and sensors {best} does more than the task proxy"
                   if separated(proxy, b) else "with overlapping intervals")
            out.append(f"The task proxy alone is below {best}, the best baseline ({rate(b)}), {gap}.")
        else:
            out.append(f"The task proxy alone is at or above {best}, the best baseline ({rate(b)}).")
    steps = entry["budget"].get("task-proxy") or {}
    if len(steps) >= 2:
        order = sorted(steps, key=int)
        first, last = steps[order[0]], steps[order[-1]]
        trend = ("rises" if last["success_rate"] > first["success_rate"] else
                 "falls" if last["success_rate"] < first["success_rate"] else "stays level")
        apart = separated(first, last) or separated(last, first)
        out.append(f"Over training the task proxy alone {trend}: "
                   + " / ".join(pct(steps[s]["success_rate"]) for s in order)
                   + f" at {' / '.join(f'{int(s):,}' for s in order)} steps"
                   + (" (first and last intervals apart)." if apart else " (first and last intervals overlap)."))
    return out


def limit_rows(entry: dict, gamma: float) -> list[dict]:
    """The measured factors of one task as bars for `ppsmm.plots.figures.success_bars` (`method`: the bar's
    label): base, PPS, PPS at its best gamma, PPS with the privileged task proxy, the task proxy, the best baseline."""
    methods, top, best = entry["methods"], best_gamma(entry), best_baseline(entry["methods"])
    bars = [("base", methods.get("base")), (f"PPS\ngamma {gamma:g}", methods.get("pps")),
            (f"PPS\ngamma {float(top[0]):g}" if top else "", top[1] if top and float(top[0]) != gamma else None),
            (f"PPS gamma {gamma:g},\nprivileged\ntask proxy", entry["upper_bound"].get("pps-privileged")),
            ("task proxy\nalone", methods.get("task-proxy")),
            (f"{best}\n(best baseline)", methods.get(best) if best else None)]
    return [{**r, "method": label} for label, r in bars if r is not None]


def limits_section(gamma: float, summary: dict, figs: tuple[str, ...] = ()) -> list[str]:
    """Markdown lines: a table of the factors of PPS's success per task and the computed sentences below it;
    `figs`: the figures written (`limits-<task>` is linked where present)."""
    lines = ["## What limits PPS", "",
             "PPS succeeds when its task proxy knows the task, steering carries that into the base's field, and the "
             "base's own field does not outweigh it at the chosen gamma (paper Sec. 4). Each factor below is a row "
             "measured above on the same seeds (success with Wilson 95% intervals; in brackets the share of seeds "
             "whose first chunk heads for the right object, where measured).", "",
             f"| task | base | PPS, gamma {gamma:g} | PPS, best gamma | PPS steered by a privileged task proxy, gamma "
             f"{gamma:g} | task proxy alone | best baseline |", "|---|---|---|---|---|---|---|"]
    notes: list[str] = []
    for task, entry in summary["tasks"].items():
        methods = entry["methods"]
        pps = methods.get("pps")
        if pps is None:
            continue
        best, top = best_baseline(methods), best_gamma(entry)
        privileged, proxy = entry["upper_bound"].get("pps-privileged"), methods.get("task-proxy")
        lines.append(
            f"| {task} | {rate(methods.get('base'))}{_first_chunk(entry, 'base')} "
            f"| {rate(pps)}{_first_chunk(entry, f'pps@{gamma:g}')} "
            f"| {'pending' if top is None else f'{rate(top[1])} at gamma {top[0]}'} "
            f"| {rate(privileged)}{_first_chunk(entry, f'pps-privileged@{gamma:g}')} "
            f"| {rate(proxy)}{_first_chunk(entry, 'task-proxy')} "
            f"| {'pending' if best is None else f'{best} {rate(methods[best])}'} |")
        found = [s for s in [_steering_sentence(task, gamma, pps, privileged, methods.get(best))] if s]
        found += _proxy_sentences(task, entry, pps, proxy, best)
        if found:
            notes += [f"**{task}**", "", *[f"- {s}" for s in found], ""]
        if f"limits-{task}" in figs:
            notes += [f"![{task} limits](figures/limits-{task}.png)", ""]
    return lines + [""] + notes
