"""The one place tessera talks to USB: finding a device with pyusb, claiming it, and turning pyusb's
errors into one-line :class:`~pipeline.errors.DeviceError` messages.

Drivers (:mod:`workers.acquire.dome`, :mod:`workers.acquire.ptp`) call :func:`find_device` and wrap
every transfer in :func:`usb_errors`; nothing else in tessera imports ``usb``. A ``backend`` argument
(a :class:`usb.backend.IBackend`) reaches pyusb unchanged: libusb by default, the simulated devices
of :mod:`workers.acquire.simusb` in tests and ``--simulate``.
"""

from __future__ import annotations

import errno
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import usb.core
import usb.util

from pipeline.errors import DeviceError

UDEV_RULE = "deploy/udev/70-tessera-acquire.rules"
"""The udev rule that gives the ``plugdev`` group access to domes and cameras (Linux)."""

RESUME = "run the same command again to resume"

_UNPLUGGED = {errno.ENODEV, errno.ENOENT, errno.ESHUTDOWN, errno.EIO}
_PERMISSION = {errno.EACCES, errno.EPERM}


def _where(dev) -> str:
    if dev is None:
        return ""
    try:
        return f" {dev.idVendor:04x}:{dev.idProduct:04x} (bus {dev.bus}, address {dev.address})"
    except Exception:  # a device gone while we ask
        return ""


def describe(exc: usb.core.USBError, what: str, dev=None, timeout_ms: int | None = None) -> DeviceError:
    """The one-line :class:`DeviceError` for a pyusb error of device ``what``."""
    where = _where(dev)
    if isinstance(exc, usb.core.USBTimeoutError) or exc.errno == errno.ETIMEDOUT:
        within = f" within {timeout_ms} ms" if timeout_ms else ""
        return DeviceError(f"{what}{where}: no answer{within} (timeout): check its cable and power, then {RESUME}",
                           "timeout")
    if exc.errno in _PERMISSION:
        return DeviceError(f"{what}{where}: permission denied: install the udev rule {UDEV_RULE} "
                           f"(sudo cp {UDEV_RULE} /etc/udev/rules.d/ && sudo udevadm control --reload, "
                           "then unplug and plug the device; your user must be in group plugdev)", "permission")
    if exc.errno in _UNPLUGGED:
        return DeviceError(f"{what}{where}: unplugged during the session: plug it back in and {RESUME}",
                           "unplugged")
    if exc.errno == errno.EBUSY:
        return DeviceError(f"{what}{where}: busy: another program holds it (gphoto2, gvfs, the vendor's "
                           "software): close it and try again", "busy")
    if exc.errno == errno.EPIPE:
        return DeviceError(f"{what}{where}: refused the request (USB stall): the firmware does not speak this "
                           "protocol version, or the request was out of range", "protocol")
    return DeviceError(f"{what}{where}: USB error: {exc.strerror or exc}; {RESUME}", "protocol")


@contextmanager
def usb_errors(what: str, dev=None, timeout_ms: int | None = None) -> Iterator[None]:
    """Re-raise pyusb errors inside the block as one-line :class:`DeviceError` s."""
    try:
        yield
    except usb.core.USBError as exc:
        raise describe(exc, what, dev, timeout_ms) from None
    except usb.core.NoBackendError:
        raise DeviceError(f"{what}: no USB library found: install libusb (Debian: apt install libusb-1.0-0)",
                          "no-device") from None


def find_device(what: str, *, vendor_id: int | None = None, product_id: int | None = None,
                match: Callable | None = None, backend=None, hint: str = ""):
    """The first USB device with these ids (and for which ``match(dev)`` is true), configured.

    Raises :class:`DeviceError` ``"no-device"`` when there is none, ``"permission"`` when it
    cannot be opened.
    """
    kwargs = {}
    if vendor_id is not None:
        kwargs["idVendor"] = vendor_id
    if product_id is not None:
        kwargs["idProduct"] = product_id
    with usb_errors(what):
        dev = usb.core.find(backend=backend, custom_match=match, **kwargs)
    if dev is None:
        ids = f" {vendor_id:04x}:{product_id:04x}" if vendor_id is not None and product_id is not None else ""
        raise DeviceError(f"{what}: no USB device{ids} found: plug it in and switch it on{hint}", "no-device")
    with usb_errors(what, dev):
        try:
            dev.get_active_configuration()
        except usb.core.USBError as exc:
            if exc.errno in _PERMISSION or exc.errno in _UNPLUGGED or exc.errno == errno.ETIMEDOUT:
                raise
            dev.set_configuration()
    return dev


def interface_matching(dev, cls: int, subclass: int | None = None, protocol: int | None = None):
    """The first interface of ``dev``'s active configuration with this class (None if none)."""
    for cfg in dev:
        for intf in cfg:
            if intf.bInterfaceClass == cls and (subclass is None or intf.bInterfaceSubClass == subclass) \
                    and (protocol is None or intf.bInterfaceProtocol == protocol):
                return intf
    return None


def claim(dev, intf, what: str) -> None:
    """Detach a kernel driver holding ``intf`` (Linux) and claim it."""
    with usb_errors(what, dev):
        try:
            if dev.is_kernel_driver_active(intf.bInterfaceNumber):
                dev.detach_kernel_driver(intf.bInterfaceNumber)
        except (NotImplementedError, usb.core.USBError):
            pass  # not Linux, or nothing to detach
        usb.util.claim_interface(dev, intf)


def release(dev) -> None:
    """Give the device back (errors ignored: it may be gone already)."""
    try:
        usb.util.dispose_resources(dev)
    except Exception:  # an unplugged device cannot be released any more
        pass


def endpoint(intf, direction: int, kind: int):
    """The first endpoint of ``intf`` with this direction (``usb.util.ENDPOINT_IN/OUT``) and type."""
    return usb.util.find_descriptor(
        intf, custom_match=lambda e: usb.util.endpoint_direction(e.bEndpointAddress) == direction
        and usb.util.endpoint_type(e.bmAttributes) == kind)
