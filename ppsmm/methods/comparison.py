"""The paper's comparison, as `ppsmm bench` runs it by default: the methods of the main table (in the report's
order), those evaluated again under the task's perturbation, those of the budget axis, the method the comparison is
about, display names and the authors' reference numbers. The bench itself is generic (`ppsmm.bench.plan`, a plan
over tasks x methods); these are its defaults, kept with the methods they name."""
from __future__ import annotations

PRIMARY = "pps"
"""The method the comparison is about (the first trained method of the default main table)."""

METHODS = ("base", "pps", "specialist", "lora-mm", "dsrl", "residual", "pps-no-ref", "pps-no-vel", "pps-no-tune")
# Evaluated again under the task's perturbation, plus PPS's task proxy alone (a diagnostic): it separates a
# steered method's drop from its proxy's.
ROBUSTNESS = ("base", "pps", "lora-mm", "pps-no-ref", "task-proxy")
# The budget axis: PPS, its task proxy alone, and every baseline trained at the same budget.
BUDGET = ("pps", "task-proxy", "specialist", "lora-mm", "residual")
ABLATIONS = ("pps", "pps-no-ref", "pps-no-vel", "pps-no-tune")
REPORT_ORDER = ("base", "pps", "task-proxy", *METHODS)
"""The rows' order in the report's tables (summary.json's keys are sorted)."""

NAMES = {"base": "base (RGB only)", "pps": "PPS", "task-proxy": "task proxy alone (diagnostic)",
         "specialist": "Specialist", "lora-mm": "LoRA-MM", "dsrl": "DSRL", "residual": "Residual"}

# Authors' reference values (docs/design.md section 1, from the paper's project page and analysis section).
PAPER = {"method": "pps", "success": {"marble": 0.82, "phone": 0.86},
         "ablations": "PPS 64%, without ref 55%, without vel 50%, without tune 48%",
         "cosine": {"ref-base": 0.946, "task-ref": 0.865, "task-base": 0.767, "tuned-base": 0.890}}


def display_name(method: str) -> str:
    """A method's name in the report's prose and figures (its registered name where it has no other)."""
    return NAMES.get(method, method)
