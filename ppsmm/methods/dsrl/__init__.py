"""The DSRL baseline (offline noise-aliased): the method and its policy (`method`), offline transitions (`data`),
networks (`nets`) and the RL updates (`train`)."""
from ppsmm.methods.dsrl.method import DSRL  # noqa: F401  (registration)
