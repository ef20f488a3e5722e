# Dask configuration for the study's workers (DASK_CONFIG=experiments/dask.yaml when starting
# `dask worker` by hand; run_experiment.py --jobs applies the same to its local cluster).
distributed:
  nanny:
    pre-spawn-environ:
      # Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in its workers by default. glibc then
      # stops adapting its mmap threshold, so every large temporary (DGL's subgraphs, the
      # matching's arrays) is a fresh mmap: measured here 1.5x slower training steps and 3x the
      # system time. null unsets it; OMP_NUM_THREADS=1 and the rest stay Dask's.
      MALLOC_TRIM_THRESHOLD_: null
