#!/bin/bash
# A pool of dask workers for the tessera service as one SLURM job: the scheduler on the job's first
# node, one single-threaded worker per allocated core. The scheduler's address is written to
# $TESSERA_SCHEDULER_FILE on the shared file system; point the service at it:
#   sbatch deploy/slurm/tessera-workers.sbatch
#   TESSERA_CLUSTER=$(cat ~/tessera-scheduler.address) tessera serve ...
# (Or let the service submit its own worker jobs: TESSERA_CLUSTER=slurm with
#  TESSERA_CLUSTER_CONFIG=deploy/cluster.yaml; dask-jobqueue then calls sbatch itself.)
#SBATCH --job-name=tessera-workers
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=16
#SBATCH --cpus-per-task=1
#SBATCH --mem-per-cpu=6G
#SBATCH --time=12:00:00
#SBATCH --output=tessera-workers-%j.log
set -euo pipefail
: "${TESSERA_VENV:=$HOME/tessera-venv}"          # a venv with `pip install 'tessera[slurm]'`
: "${TESSERA_SCHEDULER_FILE:=$HOME/tessera-scheduler.json}"
source "$TESSERA_VENV/bin/activate"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
export DASK_CONFIG="$(cd "$(dirname "$0")/.." && pwd)"   # deploy/dask.yaml: the workers' settings
rm -f "$TESSERA_SCHEDULER_FILE"
dask scheduler --scheduler-file "$TESSERA_SCHEDULER_FILE" --port 8786 --dashboard-address :8787 &
until [ -s "$TESSERA_SCHEDULER_FILE" ]; do sleep 1; done
python -c "import json,sys; print(json.load(open(sys.argv[1]))['address'])" "$TESSERA_SCHEDULER_FILE" \
  > "${TESSERA_SCHEDULER_FILE%.json}.address"
# one worker process per task, node-local scratch (the workers need no shared scratch: jobs
# stage their files from the object store); a worker ends when its scheduler goes away, so each
# task starts its worker again until the job ends
srun --ntasks="$SLURM_NTASKS" bash -c 'while :; do
  dask worker --scheduler-file "$0" --nthreads 1 --memory-limit 6GiB --local-directory "${TMPDIR:-/tmp}" \
    --death-timeout 120 || true
  sleep 2
done' "$TESSERA_SCHEDULER_FILE"
