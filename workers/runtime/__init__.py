"""Where and how the work runs: clusters, their workers' start, the tasks of a job, progress.

- :mod:`workers.runtime.cluster`: the dask client of a job (a local cluster or an existing scheduler);
- :mod:`workers.runtime.backends`: SLURM and Kubernetes clusters;
- :mod:`workers.runtime.forkserver` and :mod:`workers.runtime.preload`: local workers forked from a server
  that has imported the fit once;
- :mod:`workers.runtime.lineage`: the tasks a job spawned, and the workers to restart to stop them;
- :mod:`workers.runtime.progress`: progress callbacks and the terminal bar.
"""
