# The cluster configuration file of `--cluster slurm|kubernetes` (`--cluster-config FILE`, or
# TESSERA_CLUSTER_CONFIG for the service). One section per backend; its keys are the keyword
# arguments of dask_jobqueue.SLURMCluster / dask_kubernetes.operator.KubeCluster, plus tessera's
# own `workers: N` (jobs or pods to start) or `adapt: {minimum: M, maximum: N}`.
slurm:
  queue: compute            # the partition
  account: heritage-lab     # drop if your site has no accounts
  cores: 1                  # one dask worker per job, one thread: the fit uses one core a block
  processes: 1
  memory: 6GiB              # a 24 Mpx x 50-image tile's blocks in flight, with margin
  walltime: "04:00:00"
  local_directory: $TMPDIR  # node-local scratch
  log_directory: slurm-logs
  job_script_prologue:
    - module load python/3.11   # or: source /path/to/tessera-venv/bin/activate
  adapt: {minimum: 2, maximum: 64}
kubernetes:
  name: tessera
  image: ghcr.io/example/tessera:0.1.0
  n_workers: 4
  resources:
    requests: {cpu: "1", memory: 6Gi}
    limits: {memory: 7Gi}
  env:
    OMP_NUM_THREADS: "1"
