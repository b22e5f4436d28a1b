# dask configuration for the workers of your own cluster (`tessera fit --scheduler ADDRESS`).
# tessera's local cluster sets the same (workers/runtime/cluster.py WORKER_ENVIRON). Put this file in
# ~/.config/dask/ (or a directory named by DASK_CONFIG) on every machine that runs `dask worker`
# (with tessera installed there too).
distributed:
  nanny:
    pre-spawn-environ:
      # distributed sets 65536, which switches off glibc's dynamic mmap threshold: the fit's
      # temporaries are then page-faulted in afresh every time (the kernel ran ~1.9x slower)
      MALLOC_TRIM_THRESHOLD_: null
  worker:
    preload:
      # load the fit's modules and its compiled kernel while the worker starts
      - workers.runtime.preload
