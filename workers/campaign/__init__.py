"""Campaigns: many tiles of one surface -> one stitched, multi-resolution result.

- :mod:`workers.campaign.run`: the campaign (:func:`~workers.campaign.run.run_campaign`, what ``tessera run``,
  ``tessera demo`` and the service call);
- :mod:`workers.campaign.stitch`: the stitch of fitted tiles (:func:`~workers.campaign.stitch.stitch_results`,
  ``tessera stitch``);
- :mod:`workers.campaign.stitch_job` and :mod:`workers.campaign.stitch_tasks`: the stitch as tasks on the
  workers, tiles read from and the mosaic written to a store (:mod:`workers.campaign.stitch_store`: the
  tasks' batched reads and writes);
- :mod:`workers.campaign.pyramid`: the OME-Zarr pyramid of a stitched layer.
"""
