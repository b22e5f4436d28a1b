"""The eRTI WebGL viewer: static ``index.html``, ``viewer.js`` and ``viewer.css`` (package data).

`tessera export --format iiif` copies them next to the IIIF tiles and ``erti.json``; any static web
server (or the service) can then serve the folder. No build step, no plug-in.
"""

from pathlib import Path

ASSETS = Path(__file__).resolve().parent
"""Folder holding the viewer's files."""
