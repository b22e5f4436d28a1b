"""Light calibration: a capture folder's spheres (or none) -> light directions and near-light positions -> files.

- :mod:`workers.lights.source`: the images it reads, once, in linear values;
- :mod:`workers.lights.run`: the calibration (:func:`~workers.lights.run.run_lights`, what ``tessera lights``
  and the service call; :func:`~workers.lights.run.run_sphere_free` without a sphere);
- :mod:`workers.lights.report`: what it found and the ``.lp`` / ``lights.json`` / ``capture.json`` it writes.
"""
