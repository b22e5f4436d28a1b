"""Campaigns whose files live in an object store, on workers that share no file system.

- :mod:`workers.store.campaign`: the campaign in the store (:func:`~workers.store.campaign.run_campaign_in_store`)
  and its tiles' fits (:func:`~workers.store.campaign.fit_tile_to_store`);
- :mod:`workers.store.tile_tasks`: the tiles' tasks on the cluster (resubmitted when lost, never two at once
  for a tile);
- :mod:`workers.store.blocks`: a tile's partial fit copied to the store block by block (resumable);
- :mod:`workers.store.export`: the static export of a stored mosaic, by tasks, into the store;
- :mod:`workers.store.worker`: the dask worker a store task runs on.
"""
