"""Methods registered in `ppsmm.METHODS`: each trains into a run directory and loads as a ChunkPolicy."""
from ppsmm.methods import dsrl, lora_mm, pps, residual, simple  # noqa: F401  (registration)
from ppsmm.methods.common import Method, RunContext, load_run, train_run

__all__ = ["Method", "RunContext", "load_run", "train_run"]
