"""tessera's workers: open stores, run dask, retry, report progress; the command line lives here."""
