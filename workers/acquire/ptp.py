"""PTP (ISO 15740, the Picture Transfer Protocol of DSLR and mirrorless cameras) over USB, on pyusb.

The USB transport is the Still Image Capture Device class (interface class 6, subclass 1,
protocol 1): a bulk-out endpoint carries command and data containers to the camera, a bulk-in
endpoint carries data and response containers back, an interrupt-in endpoint carries events.
A container is ``length (u32) | type (u16) | code (u16) | transaction id (u32) | payload``, little
endian; command and response payloads are up to five u32 parameters.

A capture is: ``InitiateCapture`` -> event ``ObjectAdded`` (the new object's handle) ->
``GetObjectInfo`` (its file name and size) -> ``GetObject`` (the bytes) -> optionally
``DeleteObject`` (so the card does not fill up).
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import usb.core
import usb.util

from pipeline.errors import DeviceError
from workers.acquire.usbio import claim, describe, endpoint, find_device, interface_matching, release, usb_errors

# container types
COMMAND, DATA, RESPONSE, EVENT = 1, 2, 3, 4
HEADER = struct.Struct("<IHHI")

# operations
OP_GET_DEVICE_INFO = 0x1001
OP_OPEN_SESSION = 0x1002
OP_CLOSE_SESSION = 0x1003
OP_GET_OBJECT_INFO = 0x1008
OP_GET_OBJECT = 0x1009
OP_DELETE_OBJECT = 0x100B
OP_INITIATE_CAPTURE = 0x100E

# responses
RC_OK = 0x2001
RC_GENERAL_ERROR = 0x2002
RC_SESSION_NOT_OPEN = 0x2003
RC_INVALID_OBJECT_HANDLE = 0x2009
RC_STORE_FULL = 0x200C
RC_DEVICE_BUSY = 0x2019
RC_SESSION_ALREADY_OPEN = 0x201E
RESPONSES = {RC_OK: "OK", RC_GENERAL_ERROR: "general error", RC_SESSION_NOT_OPEN: "session not open",
             RC_INVALID_OBJECT_HANDLE: "invalid object handle", RC_STORE_FULL: "card full",
             RC_DEVICE_BUSY: "device busy", RC_SESSION_ALREADY_OPEN: "session already open",
             0x2005: "operation not supported", 0x200D: "card write-protected", 0x2013: "no card"}

# events
EV_OBJECT_ADDED = 0x4002
EV_CAPTURE_COMPLETE = 0x400D

# object formats
FMT_EXIF_JPEG = 0x3801
FMT_TIFF = 0x380D
FMT_UNDEFINED = 0x3000

STILL_IMAGE_CLASS = (6, 1, 1)
CHUNK = 512 * 1024  # bytes per bulk read (a multiple of every packet size)


def pack_container(kind: int, code: int, transaction: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), kind, code, transaction) + payload


def pack_params(*params: int) -> bytes:
    return struct.pack(f"<{len(params)}I", *params)


def unpack_container(data: bytes) -> tuple[int, int, int, int, bytes]:
    """``(length, type, code, transaction, payload)`` of a container's first bytes."""
    if len(data) < HEADER.size:
        raise DeviceError(f"camera: a PTP container of {len(data)} bytes (at least {HEADER.size} expected)", "protocol")
    length, kind, code, tid = HEADER.unpack_from(data)
    return length, kind, code, tid, bytes(data[HEADER.size:])


def pack_string(text: str) -> bytes:
    """A PTP string: the number of UTF-16 code units including the final NUL (u8), then them."""
    if not text:
        return b"\x00"
    units = (text + "\x00").encode("utf-16-le")
    return bytes([len(units) // 2]) + units


def unpack_string(data: bytes, offset: int) -> tuple[str, int]:
    n = data[offset]
    raw = data[offset + 1: offset + 1 + 2 * n]
    return raw.decode("utf-16-le").rstrip("\x00"), offset + 1 + 2 * n


OBJECT_INFO = struct.Struct("<IHHIHIIIIIIIHII")  # up to SequenceNumber; then Filename, dates, keywords


@dataclass(frozen=True)
class ObjectInfo:
    """The fields of a PTP ObjectInfo dataset that acquisition uses."""

    storage: int
    format: int
    size: int
    width: int
    height: int
    filename: str


def pack_object_info(info: ObjectInfo) -> bytes:
    fixed = OBJECT_INFO.pack(info.storage, info.format, 0, info.size, 0, 0, 0, 0, info.width, info.height,
                             16, 0, 0, 0, 0)
    return fixed + pack_string(info.filename) + pack_string("") + pack_string("") + pack_string("")


def unpack_object_info(data: bytes) -> ObjectInfo:
    if len(data) < OBJECT_INFO.size + 1:
        raise DeviceError(f"camera: ObjectInfo of {len(data)} bytes is too short", "protocol")
    f = OBJECT_INFO.unpack_from(data)
    name, _ = unpack_string(data, OBJECT_INFO.size)
    return ObjectInfo(storage=f[0], format=f[1], size=f[3], width=f[8], height=f[9], filename=name)


@dataclass(frozen=True)
class Shot:
    """One photograph as the camera delivered it: the file's bytes and its name on the camera."""

    data: bytes
    filename: str


class PtpCamera:
    """A PTP camera on USB: open a session, capture, download, delete.

    Parameters
    ----------
    vendor_id, product_id : int, optional
        Pick one camera; the first still-image device otherwise.
    backend : usb.backend.IBackend, optional
    timeout_ms : int
        Per transfer.
    capture_timeout_s : float
        How long to wait for ``ObjectAdded`` after ``InitiateCapture`` (long exposures, autofocus).
    delete : bool
        Delete each object from the camera once downloaded.
    """

    what = "camera"

    def __init__(self, *, vendor_id: int | None = None, product_id: int | None = None, backend=None,
                 timeout_ms: int = 5000, capture_timeout_s: float = 30.0, delete: bool = True):
        self.vendor_id, self.product_id, self.backend = vendor_id, product_id, backend
        self.timeout_ms, self.capture_timeout_s, self.delete = timeout_ms, capture_timeout_s, delete
        self.dev = None
        self._tid = 0
        self._session = False

    # -- transport ---------------------------------------------------------------------------------

    def open(self) -> None:
        """Find the camera, claim its still-image interface and open a PTP session."""
        def is_camera(dev) -> bool:
            try:
                return interface_matching(dev, *STILL_IMAGE_CLASS) is not None
            except Exception:  # a device whose descriptors cannot be read is not ours
                return False

        self.dev = find_device(self.what, vendor_id=self.vendor_id, product_id=self.product_id, match=is_camera,
                               backend=self.backend, hint=" in PC / PTP mode (not mass storage)")
        intf = interface_matching(self.dev, *STILL_IMAGE_CLASS)
        if intf is None:
            raise DeviceError(f"camera {self.dev.idVendor:04x}:{self.dev.idProduct:04x}: has no PTP (still image) "
                              "interface: set its USB mode to PTP", "protocol")
        claim(self.dev, intf, self.what)
        self.ep_out = endpoint(intf, usb.util.ENDPOINT_OUT, usb.util.ENDPOINT_TYPE_BULK)
        self.ep_in = endpoint(intf, usb.util.ENDPOINT_IN, usb.util.ENDPOINT_TYPE_BULK)
        self.ep_event = endpoint(intf, usb.util.ENDPOINT_IN, usb.util.ENDPOINT_TYPE_INTR)
        if self.ep_out is None or self.ep_in is None or self.ep_event is None:
            raise DeviceError("camera: its PTP interface lacks the bulk-in, bulk-out or interrupt endpoint", "protocol")
        self._tid = 0
        code, _, _ = self.transaction(OP_OPEN_SESSION, 1, check=False)
        if code not in (RC_OK, RC_SESSION_ALREADY_OPEN):
            raise DeviceError(f"camera: OpenSession answered {RESPONSES.get(code, hex(code))}", "protocol")
        self._session = True

    def _write(self, data: bytes) -> None:
        with usb_errors(self.what, self.dev, self.timeout_ms):
            self.dev.write(self.ep_out, data, timeout=self.timeout_ms)

    def _read(self, ep, size: int, timeout_ms: int) -> bytes:
        with usb_errors(self.what, self.dev, timeout_ms):
            return bytes(self.dev.read(ep, size, timeout=timeout_ms))

    def _read_container(self) -> tuple[int, int, int, bytes]:
        """One whole container from bulk-in: ``(type, code, transaction, payload)``."""
        first = self._read(self.ep_in, CHUNK, self.timeout_ms)
        length, kind, code, tid, payload = unpack_container(first)
        parts, got = [payload], len(first)
        while got < length:
            more = self._read(self.ep_in, min(CHUNK, length - got + 512), self.timeout_ms)
            if not more:
                raise DeviceError(f"camera: a data phase ended after {got} of {length} bytes", "protocol")
            parts.append(more)
            got += len(more)
        return kind, code, tid, b"".join(parts)[: length - HEADER.size]

    def transaction(self, op: int, *params: int, data_in: bool = False, check: bool = True):
        """Run one operation: ``(response code, response params, data or None)``."""
        self._tid += 1
        tid = self._tid
        self._write(pack_container(COMMAND, op, tid, pack_params(*params)))
        data = None
        kind, code, rtid, payload = self._read_container()
        if kind == DATA:
            data = payload
            kind, code, rtid, payload = self._read_container()
        if kind != RESPONSE or rtid != tid:
            raise DeviceError(f"camera: expected the response of transaction {tid}, got container type {kind} "
                              f"of transaction {rtid}", "protocol")
        if data_in and data is None:
            raise DeviceError(f"camera: operation {op:#06x} returned no data", "protocol")
        if check and code != RC_OK:
            raise DeviceError(f"camera: operation {op:#06x} answered {RESPONSES.get(code, hex(code))}", "protocol")
        n = len(payload) // 4
        return code, list(struct.unpack(f"<{n}I", payload[: 4 * n])), data

    def wait_event(self, code: int, timeout_s: float) -> list[int]:
        """Read events until one with ``code`` arrives; returns its parameters."""
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise DeviceError(f"camera: no ObjectAdded event within {timeout_s:g} s of InitiateCapture "
                                  "(timeout): is autofocus failing, or is the card full?", "timeout")
            try:
                raw = bytes(self.dev.read(self.ep_event, 64, timeout=max(1, int(min(left, 1.0) * 1000))))
            except usb.core.USBTimeoutError:
                continue
            except usb.core.USBError as exc:
                raise describe(exc, self.what, self.dev) from None
            _, kind, ev, _, payload = unpack_container(raw)
            if kind == EVENT and ev == code:
                n = len(payload) // 4
                return list(struct.unpack(f"<{n}I", payload[: 4 * n]))

    # -- operations --------------------------------------------------------------------------------

    def capture(self) -> Shot:
        """Take one photograph and download it."""
        self.transaction(OP_INITIATE_CAPTURE, 0, 0)
        handle = self.wait_event(EV_OBJECT_ADDED, self.capture_timeout_s)[0]
        _, _, raw = self.transaction(OP_GET_OBJECT_INFO, handle, data_in=True)
        info = unpack_object_info(raw)
        _, _, data = self.transaction(OP_GET_OBJECT, handle, data_in=True)
        if info.size and len(data) != info.size:
            raise DeviceError(f"camera: {info.filename}: downloaded {len(data)} of {info.size} bytes", "protocol")
        if self.delete:
            self.transaction(OP_DELETE_OBJECT, handle, 0)
        return Shot(data=data, filename=info.filename or "image.jpg")

    def close(self) -> None:
        if self.dev is None:
            return
        if self._session:
            try:
                self.transaction(OP_CLOSE_SESSION, check=False)
            except DeviceError:
                pass  # gone already
        self._session = False
        release(self.dev)
        self.dev = None

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
