"""The bench's results at a glance: one markdown table, a row per method, read off `summary.json`. With the
validation protocol's rows (`ppsmm.bench.validation`), each task has two columns: the validated choice (the main
comparison: step and gamma chosen on validation layouts) and the paper's fixed protocol; without them, one column
per task of the fixed protocol. The report opens with it and the README's benchmark section carries the same
lines, which a test holds to the committed summary, so the README cannot drift from the measured numbers."""
from __future__ import annotations

from ppsmm.bench.report_tables import best_gamma, rate, row_title
from ppsmm.bench.summary import is_diagnostic
from ppsmm.bench.validation import chosen_for
from ppsmm.methods.comparison import PAPER, PRIMARY, REPORT_ORDER, display_name


def _cell(r: dict | None, bold: bool = False) -> str:
    return f"**{rate(r)}**" if bold and r is not None else rate(r)


def _best_gamma(entry: dict) -> str:
    top = best_gamma(entry)
    return "pending" if top is None else f"{rate(top[1])} (gamma {float(top[0]):.1f})"


def _order(labels: list[str], primary: str) -> list[str]:
    first = ("base", primary, *REPORT_ORDER)  # summary.json's keys are sorted; this is the report's order
    return [m for m in dict.fromkeys(first) if m in labels] + sorted(m for m in labels if m not in first)


def _best(methods: dict[str, dict]) -> str | None:
    """The trained method with the highest success (neither the base nor a diagnostic row), None before any."""
    trained = {m: r for m, r in methods.items() if m != "base" and not is_diagnostic(m)}
    return max(trained, key=lambda m: trained[m]["success_rate"]) if trained else None


def _steps(n: int) -> str:
    return f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else f"{n:,}"


def _choice(r: dict) -> str:
    """`5k steps, gamma 2`: what the validation layouts chose for a row (nothing for the base)."""
    if r.get("external"):
        return " (one checkpoint, not validated)"
    if r.get("steps") is None:
        return ""
    steps = _steps(r["steps"])
    gamma = "" if r.get("gamma") is None else f", gamma {r['gamma']:g}"
    return f" ({steps} steps{gamma})"


def _validated_table(summary: dict, gamma: float, primary: str) -> list[str]:
    """Per task the validated cell (with the step and gamma chosen) and the fixed protocol's cell beside it."""
    tasks = summary["tasks"]
    blocks = {t: (e.get("validated") or {}).get("methods", {}) for t, e in tasks.items()}
    labels = list(dict.fromkeys(m for t, e in tasks.items() for m in (*blocks[t], *e["methods"])))
    best = {t: (_best(blocks[t]), _best(e["methods"])) for t, e in tasks.items()}
    chosen = set(chosen_for(summary["config"].get("methods", ()), summary["config"].get("validation_episodes")))
    fixed = f"paper protocol ({_steps(summary['steps_per_stage'])} steps, gamma {gamma:g})"
    head = " | ".join(f"{t.capitalize()}, validated | {t.capitalize()}, {fixed}" for t in tasks)
    lines = [f"| method | {head} |", "|---|" + "---|---|" * len(tasks)]
    for m in _order(labels, primary):
        cells = []
        for t, e in tasks.items():
            v = blocks[t].get(m)
            if v is None and m not in chosen and m != "base":
                cells.append("-")  # nothing to choose: a diagnostic, an external policy the task lacks
            else:
                cells.append(_cell(v, best[t][0] == m) + ("" if v is None else _choice(v)))
            cells.append(_cell(e["methods"].get(m), best[t][1] == m))
        own = next((e["methods"].get(m) or blocks[t].get(m) for t, e in tasks.items()
                    if m in e["methods"] or m in blocks[t]), None)
        lines.append(f"| {row_title(display_name(m), own)} | " + " | ".join(cells) + " |")
    if PAPER["method"] in labels:
        paper = [f"- | *~{PAPER['success'][t] * 100:.0f}%*" if t in PAPER["success"] else "- | -" for t in tasks]
        lines.append(f"| *paper, {display_name(PAPER['method'])} (their tasks)* | " + " | ".join(paper) + " |")
    return lines


def glance_table(summary: dict, gamma: float, primary: str = PRIMARY) -> list[str]:
    """Markdown lines: success with Wilson 95% intervals per method and task, the best trained method of each
    column in bold, `pending` where not yet measured. With validated rows: the validated column (its step and
    gamma beside it) and the fixed protocol's per task; without: the fixed protocol's, the primary method's best
    gamma of its sweep (chosen on the evaluation seeds, so never a method's result) and the paper's own numbers as
    extra rows. A row the validation protocol chooses nothing for (a diagnostic such as the task proxy alone) is
    `-` in the validated column; one it chooses for but has not yet is `pending`."""
    tasks = summary["tasks"]
    if any((e.get("validated") or {}).get("methods") for e in tasks.values()):
        return _validated_table(summary, gamma, primary)
    labels = list(dict.fromkeys(m for entry in tasks.values() for m in entry["methods"]))
    order = _order(labels, primary)
    swept = any(float(g) > 0 for entry in tasks.values() for g in entry["gamma"])
    best = {task: _best(entry["methods"]) for task, entry in tasks.items()}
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
