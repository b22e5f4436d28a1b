# dask-jobqueue's own configuration (put it in ~/.config/dask/ or $DASK_CONFIG) for sites that
# prefer dask's settings to tessera's --cluster-config; SLURMCluster() then takes these defaults.
jobqueue:
  slurm:
    name: tessera-worker
    queue: compute
    cores: 1
    processes: 1
    memory: 6GiB
    walltime: "04:00:00"
    local-directory: $TMPDIR
    log-directory: slurm-logs
    worker-extra-args: ["--death-timeout", "120"]
    job-script-prologue: ["source $HOME/tessera-venv/bin/activate"]
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: null
  worker:
    preload: [workers.runtime.preload]
