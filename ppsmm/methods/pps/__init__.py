"""PPS (paper Sec. 4) and its ablations: the methods (`method`), the reference stage (`stages`), the steered
policy (`policy`) with its paired expert (`paired`), and a chunk-latency measurement (`latency`)."""
from ppsmm.methods.pps.method import PPS, PPSNoRef, PPSNoTune, PPSNoVel  # noqa: F401  (registration)
from ppsmm.methods.pps.policy import Steered

__all__ = ["PPS", "PPSNoRef", "PPSNoTune", "PPSNoVel", "Steered"]
