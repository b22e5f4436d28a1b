"""Acquisition: taking capture sets where they are made.

- :mod:`~workers.acquire.usbio`: the only module that talks to USB (pyusb), and its one-line errors;
- :mod:`~workers.acquire.dome`: the dome driver interface, the USB driver of the tessera dome
  protocol (``docs/DOME-USB.md``) and dome files;
- :mod:`~workers.acquire.ptp`: PTP (ISO 15740) cameras on USB; :mod:`~workers.acquire.folder`:
  cameras tethered by their own software (a watched folder);
- :mod:`~workers.acquire.session`: the dome session; :mod:`~workers.acquire.freehand`: the
  free-hand session with live coverage (:mod:`~workers.acquire.coverage`);
- :mod:`~workers.acquire.capture_set`: the resumable set written as a session goes;
- :mod:`~workers.acquire.upload`: the hand-over to the service (tus);
- :mod:`~workers.acquire.simusb`: simulated devices behind a pyusb backend (tests, ``--simulate``).
"""
