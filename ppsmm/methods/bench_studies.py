"""The built-in methods' bench studies and report sections (`ppsmm.bench.contrib.BENCH_STUDIES`,
`REPORT_SECTIONS`), registered when the bench first asks for them: only the bench imports them, so training and evaluation never load the bench."""
from ppsmm.methods.pps import bench, report  # noqa: F401  (registration)
