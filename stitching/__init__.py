"""tessera stitching: register tiles of a campaign, harmonise, blend, write the pyramid."""
