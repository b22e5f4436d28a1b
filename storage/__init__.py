"""The storage floor, below ``stitching``, ``workers`` and ``api``: store access, tree copies, CRCs and retries."""
