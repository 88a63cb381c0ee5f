"""The bench's results at a glance: one markdown table, a row per method and a column per task, read off
`summary.json`. The report opens with it and the README's benchmark section carries the same lines, which a test
holds to the committed summary, so the README cannot drift from the measured numbers."""
from __future__ import annotations

from ppsmm.bench.config import ALL_METHODS
from ppsmm.bench.report_sections import PAPER
from ppsmm.bench.report_tables import best_gamma, rate
from ppsmm.bench.summary import is_diagnostic

NAMES = {"base": "base (RGB only)", "task-proxy": "task proxy alone (diagnostic)", "specialist": "Specialist",
         "lora-mm": "LoRA-MM", "dsrl": "DSRL", "residual": "Residual"}


def _cell(r: dict | None, bold: bool = False) -> str:
    return f"**{rate(r)}**" if bold and r is not None else rate(r)


def _best_gamma(entry: dict) -> str:
    top = best_gamma(entry)
    return "pending" if top is None else f"{rate(top[1])} (gamma {float(top[0]):.1f})"


def glance_table(summary: dict, gamma: float) -> list[str]:
    """Markdown lines: success with Wilson 95% intervals per method and task, the best trained method of each task
    in bold; PPS's best gamma of the sweep and the paper's PPS as extra rows. `pending` where not yet measured."""
    tasks = summary["tasks"]
    labels = list(dict.fromkeys(m for entry in tasks.values() for m in entry["methods"]))
    first = ("base", "pps", "task-proxy", *ALL_METHODS)  # summary.json's keys are sorted; this is the report's order
    order = [m for m in dict.fromkeys(first) if m in labels] + sorted(m for m in labels if m not in first)
    best = {}
    for task, entry in tasks.items():
        trained = {m: r for m, r in entry["methods"].items() if m != "base" and not is_diagnostic(m)}
        best[task] = max(trained, key=lambda m: trained[m]["success_rate"]) if trained else None
    lines = ["| method | " + " | ".join(t.capitalize() for t in tasks) + " |", "|---|" + "---|" * len(tasks)]
    for m in order:
        name = f"PPS, gamma {gamma:g}" if m == "pps" else NAMES.get(m, m)
        cells = [_cell(entry["methods"].get(m), bold=best[t] == m) for t, entry in tasks.items()]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if m == "pps":
            sweep = " | ".join(_best_gamma(e) for e in tasks.values())
            lines.append(f"| PPS, best gamma of the sweep | {sweep} |")
    paper = [f"*~{PAPER['success'][t] * 100:.0f}%*" if t in PAPER["success"] else "-" for t in tasks]
    return lines + ["| *paper, PPS (their tasks)* | " + " | ".join(paper) + " |"]
