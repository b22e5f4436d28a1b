"""The chunked fit of one capture set on dask, and what is read back from its result.

- :mod:`workers.fit.input`: the fit's input (a capture folder or an ingested store), every image decoded once;
- :mod:`workers.fit.basis`: the learnt basis of a capture or of a whole campaign;
- :mod:`workers.fit.run`: the fit (:func:`~workers.fit.run.run_fit`, what ``tessera fit`` calls);
- :mod:`workers.fit.results`: its result store: block writes, markers, resume checks, the finish;
- :mod:`workers.fit.relight`: a whole result relit into an image (``tessera relight``).
"""
