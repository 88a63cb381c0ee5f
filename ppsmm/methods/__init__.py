"""Methods registered in `ppsmm.METHODS`, one folder each (config, networks, training, policy): each trains into
a run directory and loads as a ChunkPolicy. `common` is the contract, `context` what every method trains from, `shared` what several methods reuse."""
from ppsmm.methods import base, dsrl, lora_mm, pps, residual, specialist  # noqa: F401  (registration)
from ppsmm.methods.common import LoadOptions, Method, load_method_policy, load_run, train_run
from ppsmm.methods.context import RunContext

__all__ = ["LoadOptions", "Method", "RunContext", "load_method_policy", "load_run", "train_run"]
