"""`ppsmm bench`: the whole cross-modality comparison, resumable stage by stage (docs/design.md section 4)."""
from ppsmm.bench.config import ALL_METHODS, BenchConfig
from ppsmm.bench.driver import run_bench

__all__ = ["ALL_METHODS", "BenchConfig", "run_bench"]
