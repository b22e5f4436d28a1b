"""Simulated USB devices: a dome controller and a PTP camera behind a pyusb backend of our own.

:class:`SimBackend` is a :class:`usb.backend.IBackend`: pyusb's ``usb.core.find(backend=...)``
enumerates its devices and every transfer of :class:`~workers.acquire.dome.UsbDome` and
:class:`~workers.acquire.ptp.PtpCamera` reaches them through pyusb as it would reach libusb. The
devices share a :class:`SimBench`: the dome sets which LED is lit, and the camera's next photograph
is rendered under that LED's direction by the simulator (``pipeline.simulate``, the scene and
light code of ``tessera simulate``), so what the camera sees follows what the dome did.

Faults, as libusb reports them (``usb.core.USBError`` with the errno a real device gives):
``permission`` (EACCES on open), ``unplug_after`` (the dome vanishes after that many LED_ON
requests: ENODEV from then on, until :meth:`SimBackend.replug`), ``hang`` (every transfer times
out), and stuck LEDs (the controller says the LED is on, no light comes: a dark photograph).
"""

from __future__ import annotations

import errno
import io
import struct
import threading
import time
from array import array
from types import SimpleNamespace

import numpy as np
import tifffile
import usb.backend
import usb.core

from pipeline.simulate.lights import make_lights
from pipeline.simulate.renderer import auto_exposure, build_maps, expose, radiance_bound, render_capture, rng_for
from pipeline.simulate.scene import Scene, load_scene
from workers.acquire import dome as D
from workers.acquire import ptp as P

SIM_CAMERA_IDS = (0x1209, 0x7E58)


def _err(message: str, code: int, eno: int) -> usb.core.USBError:
    return usb.core.USBError(message, code, eno)


NO_DEVICE = ("No such device (it may have been disconnected)", -4, errno.ENODEV)
ACCESS = ("Access denied (insufficient permissions)", -3, errno.EACCES)
PIPE = ("Pipe error", -9, errno.EPIPE)


class SimBench:
    """The scene on the copy stand and the light on it.

    Parameters
    ----------
    scene : str or Scene
        A preset name or scene file, as ``tessera simulate --scene``.
    overrides : dict, optional
        Scene keys to override (as ``--set``).
    """

    def __init__(self, scene="mosaic", overrides: dict | None = None):
        self.scene = scene if isinstance(scene, Scene) else load_scene(scene, overrides)
        self.maps, _ = build_maps(self.scene)
        self.directions, self.source = make_lights(self.scene.lights, rng_for(self.scene.seed, "lights"))
        self.exposure = auto_exposure(radiance_bound(self.maps, self.scene), self.scene)
        self.lit: tuple[int, float, float] | None = None  # (led, brightness, until (monotonic) or inf)
        self.shots = 0
        self.fired: list[int | None] = []  # the LED that lit each photograph (None: dark)

    def light(self, led: int | None, brightness: float = 1.0, duration_ms: int = 0) -> None:
        until = float("inf") if not duration_ms else time.monotonic() + duration_ms / 1000
        self.lit = None if led is None else (led, brightness, until)

    def lit_now(self) -> tuple[int, float] | None:
        if self.lit is None or time.monotonic() > self.lit[2]:
            return None
        return self.lit[0], self.lit[1]

    def photograph(self) -> np.ndarray:
        """The image ``(H, W, C)`` under the light lit now (the dark frame when none is)."""
        self.shots += 1
        lit = self.lit_now()
        self.fired.append(None if lit is None else lit[0])
        if lit is None:
            h, w = self.maps.shape
            image, _ = expose(np.zeros((h, w, 3), np.float32), self.scene, self.exposure,
                              rng_for(self.scene.seed, "noise", "acquire", self.shots))
            return image
        led, brightness = lit
        sim = render_capture(self.scene, self.maps, self.directions[led: led + 1], self.source,
                             key=("acquire", self.shots), exposure=self.exposure, gain=brightness)
        return sim.images[0]


class SimDevice:
    """A USB device of the simulation: descriptors, plugged state, transfers."""

    vendor_id = 0
    product_id = 0
    strings: dict[int, str] = {}
    interface = (0xFF, 0, 0)
    endpoints: tuple = ()

    def __init__(self, address: int):
        self.address = address
        self.plugged = True
        self.generation = 0
        self.lock = threading.Lock()

    def check(self, handle) -> None:
        if not self.plugged or handle.generation != self.generation:
            raise _err(*NO_DEVICE)

    def device_descriptor(self):
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0, bDeviceProtocol=0,
            bMaxPacketSize0=64, idVendor=self.vendor_id, idProduct=self.product_id, bcdDevice=0x0100,
            iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1, address=self.address, bus=1,
            port_number=self.address, port_numbers=(self.address,), speed=3)

    def configuration_descriptor(self):
        return SimpleNamespace(bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1, bConfigurationValue=1,
                               iConfiguration=0, bmAttributes=0x80, bMaxPower=50, extra_descriptors=[])

    def interface_descriptor(self):
        c, s, p = self.interface
        return SimpleNamespace(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
                               bNumEndpoints=len(self.endpoints), bInterfaceClass=c, bInterfaceSubClass=s,
                               bInterfaceProtocol=p, iInterface=0, extra_descriptors=[])

    def endpoint_descriptor(self, i: int):
        address, attributes, size = self.endpoints[i]
        return SimpleNamespace(bLength=7, bDescriptorType=5, bEndpointAddress=address, bmAttributes=attributes,
                               wMaxPacketSize=size, bInterval=1 if attributes == 3 else 0, bRefresh=0,
                               bSynchAddress=0, extra_descriptors=[])

    def string(self, index: int) -> bytes:
        if index == 0:
            return bytes([4, 3]) + struct.pack("<H", 0x0409)
        text = self.strings.get(index, "").encode("utf-16-le")
        return bytes([2 + len(text), 3]) + text

    def control(self, bm: int, req: int, value: int, index: int, data: bytes, length: int) -> bytes | int:
        """A standard or vendor control request; returns the IN data or the OUT length."""
        if bm == 0x80 and req == 6 and value >> 8 == 3:  # GET_DESCRIPTOR (string)
            return self.string(value & 0xFF)[:length]
        raise _err(*PIPE)


class SimDome(SimDevice):
    """A dome controller speaking the tessera dome protocol (docs/DOME-USB.md)."""

    vendor_id, product_id = D.DEFAULT_VENDOR_ID, D.DEFAULT_PRODUCT_ID
    strings = {1: "tessera", 2: "simulated dome", 3: "SIM-DOME-1"}
    max_brightness = 1000

    def __init__(self, bench: SimBench, *, address: int = 5, stuck: set[int] | None = None,
                 unplug_after: int | None = None, protocol_version: int = D.PROTOCOL_VERSION):
        super().__init__(address)
        self.bench = bench
        self.count = len(bench.directions)
        self.stuck = set(stuck or ())
        self.unplug_after = unplug_after
        self.version = protocol_version
        self.led_on_requests = 0
        self.state_lit: int | None = None

    def control(self, bm, req, value, index, data, length):
        if bm == D.VENDOR_IN and req == D.REQ_GET_INFO:
            return D.INFO.pack(self.version, self.count, self.max_brightness, 0)[:length]
        if bm == D.VENDOR_IN and req == D.REQ_GET_STATUS:
            lit = self.state_lit
            state = 0 if lit is None else 1
            return D.STATUS.pack(state, D.NO_LED if lit is None else lit, 0, 0)[:length]
        if bm == D.VENDOR_OUT and req == D.REQ_LED_ON:
            if not 0 <= value < self.count or not 1 <= index <= self.max_brightness or len(data) != D.DURATION.size:
                raise _err(*PIPE)
            if self.unplug_after is not None and self.led_on_requests >= self.unplug_after:
                self.plugged = False
                self.bench.light(None)
                raise _err(*NO_DEVICE)
            self.led_on_requests += 1
            (duration,) = D.DURATION.unpack(bytes(data))
            self.state_lit = value
            self.bench.light(None if value in self.stuck else value, index / self.max_brightness, duration)
            return len(data)
        if bm == D.VENDOR_OUT and req == D.REQ_ALL_OFF:
            self.state_lit = None
            self.bench.light(None)
            return 0
        return super().control(bm, req, value, index, data, length)


class SimCamera(SimDevice):
    """A PTP camera (still image class) whose photographs come from the bench."""

    vendor_id, product_id = SIM_CAMERA_IDS
    strings = {1: "tessera", 2: "simulated PTP camera", 3: "SIM-CAM-1"}
    interface = P.STILL_IMAGE_CLASS
    endpoints = ((0x01, 2, 512), (0x82, 2, 512), (0x83, 3, 64))

    def __init__(self, bench: SimBench, *, address: int = 6):
        super().__init__(address)
        self.bench = bench
        self.session = 0
        self.objects: dict[int, tuple[P.ObjectInfo, bytes]] = {}
        self.next_handle = 1
        self.inbox: list[bytearray] = []  # containers for bulk-in, front first
        self.events: list[bytes] = []

    def _respond(self, code: int, tid: int, *params: int) -> None:
        self.inbox.append(bytearray(P.pack_container(P.RESPONSE, code, tid, P.pack_params(*params))))

    def _data(self, op: int, tid: int, payload: bytes) -> None:
        self.inbox.append(bytearray(P.pack_container(P.DATA, op, tid, payload)))

    def bulk_out(self, data: bytes) -> None:
        length, kind, op, tid, payload = P.unpack_container(data)
        if kind != P.COMMAND:
            return  # no operation of ours takes a data phase from the host
        params = list(struct.unpack(f"<{len(payload) // 4}I", payload[: len(payload) // 4 * 4]))
        if op == P.OP_OPEN_SESSION:
            code = P.RC_SESSION_ALREADY_OPEN if self.session else P.RC_OK
            self.session = params[0] if params else 1
            return self._respond(code, tid)
        if not self.session:
            return self._respond(P.RC_SESSION_NOT_OPEN, tid)
        if op == P.OP_CLOSE_SESSION:
            self.session = 0
            return self._respond(P.RC_OK, tid)
        if op == P.OP_INITIATE_CAPTURE:
            image = self.bench.photograph()
            buf = io.BytesIO()
            tifffile.imwrite(buf, image, photometric="rgb" if image.shape[-1] == 3 else "minisblack")
            handle = self.next_handle
            self.next_handle += 1
            info = P.ObjectInfo(storage=0x00010001, format=P.FMT_TIFF, size=buf.tell(), width=image.shape[1],
                                height=image.shape[0], filename=f"DSC_{handle:04d}.TIF")
            self.objects[handle] = (info, buf.getvalue())
            self._respond(P.RC_OK, tid)
            self.events.append(P.pack_container(P.EVENT, P.EV_OBJECT_ADDED, tid, P.pack_params(handle)))
            self.events.append(P.pack_container(P.EVENT, P.EV_CAPTURE_COMPLETE, tid, P.pack_params(tid)))
            return None
        if op in (P.OP_GET_OBJECT_INFO, P.OP_GET_OBJECT, P.OP_DELETE_OBJECT):
            handle = params[0] if params else 0
            if handle not in self.objects:
                return self._respond(P.RC_INVALID_OBJECT_HANDLE, tid)
            info, blob = self.objects[handle]
            if op == P.OP_GET_OBJECT_INFO:
                self._data(op, tid, P.pack_object_info(info))
            elif op == P.OP_GET_OBJECT:
                self._data(op, tid, blob)
            else:
                del self.objects[handle]
            return self._respond(P.RC_OK, tid)
        return self._respond(0x2005, tid)  # operation not supported

    def bulk_in(self, size: int) -> bytes | None:
        if not self.inbox:
            return None
        front = self.inbox[0]
        out = bytes(front[:size])
        del front[:size]
        if not front:
            self.inbox.pop(0)
        return out

    def interrupt_in(self, size: int) -> bytes | None:
        return self.events.pop(0)[:size] if self.events else None


class _Handle:
    def __init__(self, dev: SimDevice):
        self.dev = dev
        self.generation = dev.generation


class SimBackend(usb.backend.IBackend):
    """A pyusb backend whose bus holds simulated devices (see the module docstring).

    Parameters
    ----------
    devices : list of SimDevice
    permission : bool
        Opening any device fails with "Access denied", as without the udev rule.
    hang : bool
        Every transfer times out (a controller whose firmware stopped answering).
    """

    def __init__(self, devices, *, permission: bool = False, hang: bool = False):
        self.devices = list(devices)
        self.permission_denied = permission
        self.hang = hang

    @classmethod
    def dome_and_camera(cls, scene="mosaic", overrides=None, *, stuck=None, unplug_after=None, **faults):
        bench = SimBench(scene, overrides)
        return cls([SimDome(bench, stuck=stuck, unplug_after=unplug_after), SimCamera(bench)], **faults)

    @property
    def bench(self) -> SimBench:
        return self.devices[0].bench

    def replug(self) -> None:
        """Plug every unplugged device back in (a new connection: old handles stay dead)."""
        for d in self.devices:
            if not d.plugged:
                d.plugged = True
                d.generation += 1
                if isinstance(d, SimDome):
                    d.unplug_after = None

    # -- enumeration and descriptors ---------------------------------------------------------------

    def enumerate_devices(self):
        return [d for d in self.devices if d.plugged]

    def get_device_descriptor(self, dev):
        return dev.device_descriptor()

    def get_configuration_descriptor(self, dev, config):
        return dev.configuration_descriptor()

    def get_interface_descriptor(self, dev, intf, alt, config):
        if intf != 0 or alt != 0:
            raise IndexError("no such interface")
        return dev.interface_descriptor()

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        return dev.endpoint_descriptor(ep)

    def get_parent(self, dev):
        return None

    # -- handles -----------------------------------------------------------------------------------

    def open_device(self, dev):
        if not dev.plugged:
            raise _err(*NO_DEVICE)
        if self.permission_denied:
            raise _err(*ACCESS)
        return _Handle(dev)

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        dev_handle.dev.check(dev_handle)

    def get_configuration(self, dev_handle):
        dev_handle.dev.check(dev_handle)
        return 1

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        dev_handle.dev.check(dev_handle)

    def claim_interface(self, dev_handle, intf):
        dev_handle.dev.check(dev_handle)

    def release_interface(self, dev_handle, intf):
        pass

    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def detach_kernel_driver(self, dev_handle, intf):
        pass

    def attach_kernel_driver(self, dev_handle, intf):
        pass

    def clear_halt(self, dev_handle, ep):
        pass

    def reset_device(self, dev_handle):
        pass

    # -- transfers ---------------------------------------------------------------------------------

    def _hang(self, timeout):
        time.sleep(min(timeout, 50) / 1000)
        raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        dev = dev_handle.dev
        with dev.lock:
            dev.check(dev_handle)
            if self.hang:
                self._hang(timeout)
            if bmRequestType & 0x80:  # IN: fill the buffer
                answer = dev.control(bmRequestType, bRequest, wValue, wIndex, b"", len(data))
                n = len(answer)
                data[:n] = array("B", answer)
                return n
            return dev.control(bmRequestType, bRequest, wValue, wIndex, bytes(data), len(data))

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        dev = dev_handle.dev
        with dev.lock:
            dev.check(dev_handle)
            if self.hang:
                self._hang(timeout)
            dev.bulk_out(bytes(data))
            return len(data)

    def _read(self, dev_handle, buff, timeout, source) -> int:
        dev = dev_handle.dev
        with dev.lock:
            dev.check(dev_handle)
            out = None if self.hang else source(dev)(len(buff))
            if out is None:
                self._hang(timeout)
            buff[: len(out)] = array("B", out)
            return len(out)

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        return self._read(dev_handle, buff, timeout, lambda dev: dev.bulk_in)

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        return self._read(dev_handle, buff, timeout, lambda dev: dev.interrupt_in)
