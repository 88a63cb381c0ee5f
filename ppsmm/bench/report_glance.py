"""The bench's results at a glance: one markdown table, a row per method and a column per task, read off
`summary.json`. The report opens with it and the README's benchmark section carries the same lines, which a test
holds to the committed summary, so the README cannot drift from the measured numbers."""
from __future__ import annotations

from ppsmm.bench.report_tables import best_gamma, rate, row_title
from ppsmm.bench.summary import is_diagnostic
from ppsmm.methods.comparison import PAPER, PRIMARY, REPORT_ORDER, display_name


def _cell(r: dict | None, bold: bool = False) -> str:
    return f"**{rate(r)}**" if bold and r is not None else rate(r)


def _best_gamma(entry: dict) -> str:
    top = best_gamma(entry)
    return "pending" if top is None else f"{rate(top[1])} (gamma {float(top[0]):.1f})"


def glance_table(summary: dict, gamma: float, primary: str = PRIMARY) -> list[str]:
    """Markdown lines: success with Wilson 95% intervals per method and task, the best trained method of each task
    in bold; the primary method's best gamma of its sweep (where it has one) and the paper's own numbers as extra
    rows. `pending` where not yet measured."""
    tasks = summary["tasks"]
    labels = list(dict.fromkeys(m for entry in tasks.values() for m in entry["methods"]))
    first = ("base", primary, *REPORT_ORDER)  # summary.json's keys are sorted; this is the report's order
    order = [m for m in dict.fromkeys(first) if m in labels] + sorted(m for m in labels if m not in first)
    swept = any(float(g) > 0 for entry in tasks.values() for g in entry["gamma"])
    best = {}
    for task, entry in tasks.items():
        trained = {m: r for m, r in entry["methods"].items() if m != "base" and not is_diagnostic(m)}
        best[task] = max(trained, key=lambda m: trained[m]["success_rate"]) if trained else None
    lines = ["| method | " + " | ".join(t.capitalize() for t in tasks) + " |", "|---|" + "---|" * len(tasks)]
    for m in order:
        steers = m == primary and swept
        own = next((e["methods"][m] for e in tasks.values() if m in e["methods"]), None)
        name = f"{display_name(m)}, gamma {gamma:g}" if steers else row_title(display_name(m), own)
        cells = [_cell(entry["methods"].get(m), bold=best[t] == m) for t, entry in tasks.items()]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if steers:
            sweep = " | ".join(_best_gamma(e) for e in tasks.values())
            lines.append(f"| {display_name(m)}, best gamma of the sweep | {sweep} |")
    if PAPER["method"] not in order:
        return lines
    paper = [f"*~{PAPER['success'][t] * 100:.0f}%*" if t in PAPER["success"] else "-" for t in tasks]
    return lines + [f"| *paper, {display_name(PAPER['method'])} (their tasks)* | " + " | ".join(paper) + " |"]
