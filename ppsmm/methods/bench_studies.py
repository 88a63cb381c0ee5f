"""The built-in methods' bench studies (`ppsmm.bench.contrib.BENCH_STUDIES`), registered when the bench first
asks for them: only the bench imports them, so training and evaluation never load the bench."""
from ppsmm.methods.pps import bench  # noqa: F401  (registration)
