#!/bin/bash
# The Marble probe on the marble-1k proxies (the commit is in each JSON). Sequential, niced, one thread.
# From the repository root, with the stage-2 study folder marble-1k beside it (results/recipe-validation).
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MUJOCO_GL=egl
PY=.venv/bin/python
S=marble-1k
O=results/marble-probe
probe() {  # _ OUT ARGS...: skips a result already written
  local out=$O/$2.json; [ -f $out ] && return; shift 2
  echo "== $out"; date
  nice -n 10 $PY -m ppsmm.cli study marble-probe "$@" --test-seeds 3000:3100 --out $out
}
for train in 0:50 0:500 0:200 0:2000; do
  tag=${train#0:}
  for readout in linear rbf; do
    for net in reference lr3-aug copy-aug anchor0.01-aug; do
      [ -f $S/$net/model/config.json ] && probe x $net-$readout-$tag --run $S/$net --readout $readout --train-seeds $train
    done
    probe x fresh-$readout-$tag --run $S/reference --fresh --readout $readout --train-seeds $train
  done
done
date; echo done
