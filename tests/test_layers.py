"""The core's layers, as its imports draw them: the contracts import nothing above them, and the command line, the
bench and the research diagnostics are imported only from above. A new upward import fails here, naming the file."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "ppsmm"
CONTRACTS = ("ppsmm.registry", "ppsmm.specs", "ppsmm.encoder", "ppsmm.flow", "ppsmm.steering", "ppsmm.fusion",
             "ppsmm.layers", "ppsmm.precision", "ppsmm.checkpoint", "ppsmm.policies", "ppsmm.models",
             "ppsmm.bases.interface", "ppsmm.machine")
"""What every method, encoder and task is written against (docs/design.md section 3)."""


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "ppsmm":  # `from ppsmm import flow`
            found.update(f"ppsmm.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {m for m in found if m == "ppsmm" or m.startswith("ppsmm.")}


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


MODULES = {_module(p): _imports(p) for p in sorted(ROOT.rglob("*.py"))}


def test_the_contracts_import_only_contracts():
    upward = {m: sorted(i for i in deps if not _within(i, CONTRACTS))
              for m, deps in MODULES.items() if _within(m, CONTRACTS)}
    assert {m: d for m, d in upward.items() if d} == {}


@pytest.mark.parametrize("layer, importers", [
    (("ppsmm.cli", "ppsmm.commands"), ("ppsmm.cli", "ppsmm.commands")),
    # the bench is read by the command line, and by a method's own bench studies and report sections
    (("ppsmm.bench",), ("ppsmm.bench", "ppsmm.commands", "ppsmm.methods.bench_studies", "ppsmm.methods.pps.bench",
                        "ppsmm.methods.pps.report", "ppsmm.methods.pps.report_limits")),
    (("ppsmm.diagnostics",), ("ppsmm.diagnostics", "ppsmm.bench", "ppsmm.methods.pps.bench")),
])
def test_a_layer_is_imported_only_from_above(layer, importers):
    wrong = {m: sorted(i for i in deps if _within(i, layer)) for m, deps in MODULES.items()
             if not _within(m, importers)}
    assert {m: d for m, d in wrong.items() if d} == {}
