"""``tessera quality``: MSE_eRTI of a result against its capture set and the thesis's parameter search.

- :mod:`workers.quality.run`: the measures and the search (:func:`~workers.quality.run.run_quality`);
- :mod:`workers.quality.report`: the curves, minima and files it writes.
"""
