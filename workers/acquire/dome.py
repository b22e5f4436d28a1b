"""Dome control: the driver interface, the USB driver of the tessera dome protocol, dome files.

The protocol (vendor control transfers on endpoint 0, no other endpoint) is written down for
firmware authors in ``docs/DOME-USB.md``; the numbers below are that document's.

A dome file (TOML) names the dome and its calibration::

    name = "broncolor-48"
    calibration = "broncolor-48.lp"   # LED directions, one row per LED in LED order (relative path)
    vendor_id = 0x1209                # USB ids of the controller
    product_id = 0x7E57
    brightness = 1.0                  # fraction of the controller's full brightness
    duration_ms = 0                   # 0: on until the session turns it off after the photo
    settle_ms = 20                    # wait after switching on before the shutter
    gains = [1.0, 0.98, ...]          # optional: per-LED corrections (one number or [r, g, b] each)
"""

from __future__ import annotations

import struct
import time
import tomllib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline.errors import DeviceError, ParameterError
from pipeline.io.lp import read_lp, write_lp
from workers.acquire.usbio import find_device, release, usb_errors

# --------------------------------------------------------------------------------------------------
# protocol constants (docs/DOME-USB.md)

PROTOCOL_VERSION = 1
VENDOR_OUT = 0x40  # host to device, vendor, device recipient
VENDOR_IN = 0xC0  # device to host, vendor, device recipient
REQ_GET_INFO = 0x01
REQ_LED_ON = 0x02
REQ_ALL_OFF = 0x03
REQ_GET_STATUS = 0x04
INFO = struct.Struct("<BHHB2x")  # version, led count, max brightness, flags
STATUS = struct.Struct("<BHIB")  # state, lit LED (0xFFFF none), remaining ms, fault code
DURATION = struct.Struct("<I")
NO_LED = 0xFFFF
STATES = {0: "idle", 1: "lit", 2: "fault"}
FAULTS = {0: "none", 1: "over-temperature", 2: "LED open circuit", 3: "LED short circuit", 4: "supply low"}
DEFAULT_VENDOR_ID = 0x1209  # pid.codes, the open-source vendor id
DEFAULT_PRODUCT_ID = 0x7E57  # the test id a builder replaces with their own from pid.codes
TIMEOUT_MS = 1000


@dataclass(frozen=True)
class DomeStatus:
    """What the controller reports: ``state`` (idle, lit, fault), the lit LED (0-based or None),
    milliseconds left of its duration (0: until switched off) and the fault, if any."""

    state: str
    lit: int | None
    remaining_ms: int
    fault: str


class DomeDriver(ABC):
    """A dome's controller: one LED at a time."""

    name: str = "dome"

    @abstractmethod
    def open(self) -> None:
        """Find and claim the controller (raises :class:`DeviceError`)."""

    @abstractmethod
    def led_count(self) -> int:
        """Number of LEDs the controller drives."""

    @abstractmethod
    def led_on(self, index: int, *, brightness: float = 1.0, duration_ms: int = 0) -> None:
        """Switch LED ``index`` (0-based) on alone, at ``brightness`` in (0, 1], for ``duration_ms``
        (0: until :meth:`all_off`)."""

    @abstractmethod
    def all_off(self) -> None:
        """Switch every LED off."""

    @abstractmethod
    def status(self) -> DomeStatus:
        """The controller's state."""

    def close(self) -> None:
        """Release the controller."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()


class UsbDome(DomeDriver):
    """A controller speaking the tessera dome protocol (``docs/DOME-USB.md``) through pyusb."""

    def __init__(self, *, vendor_id: int = DEFAULT_VENDOR_ID, product_id: int = DEFAULT_PRODUCT_ID,
                 backend=None, timeout_ms: int = TIMEOUT_MS, name: str = "dome"):
        self.vendor_id, self.product_id = vendor_id, product_id
        self.backend = backend
        self.timeout_ms = timeout_ms
        self.name = name
        self.what = f"dome {name!r}"
        self.dev = None
        self._count = 0
        self._max = 0

    def open(self) -> None:
        self.dev = find_device(self.what, vendor_id=self.vendor_id, product_id=self.product_id,
                               backend=self.backend, hint=" (lsusb lists it; the ids are the dome file's "
                                                          "vendor_id / product_id)")
        version, self._count, self._max, _ = INFO.unpack(bytes(self._in(REQ_GET_INFO, 0, 0, INFO.size)))
        if version != PROTOCOL_VERSION:
            self.close()
            raise DeviceError(f"{self.what}: speaks dome protocol version {version}, tessera speaks "
                              f"{PROTOCOL_VERSION} (docs/DOME-USB.md): update the firmware or tessera", "protocol")
        if self._count < 1 or self._max < 1:
            self.close()
            raise DeviceError(f"{self.what}: reports {self._count} LEDs and maximum brightness {self._max}: "
                              "the firmware's GET_INFO answer is wrong", "protocol")

    def _in(self, request: int, value: int, index: int, length: int):
        self._need_open()
        with usb_errors(self.what, self.dev, self.timeout_ms):
            data = self.dev.ctrl_transfer(VENDOR_IN, request, value, index, length, timeout=self.timeout_ms)
        if len(data) != length:
            raise DeviceError(f"{self.what}: answered {len(data)} bytes to request {request:#04x}, not {length} "
                              "(docs/DOME-USB.md)", "protocol")
        return data

    def _out(self, request: int, value: int, index: int, payload: bytes = b"") -> None:
        self._need_open()
        with usb_errors(self.what, self.dev, self.timeout_ms):
            self.dev.ctrl_transfer(VENDOR_OUT, request, value, index, payload or None, timeout=self.timeout_ms)

    def _need_open(self) -> None:
        if self.dev is None:
            raise DeviceError(f"{self.what}: not open (call open() first)", "protocol")

    def led_count(self) -> int:
        self._need_open()
        return self._count

    def led_on(self, index: int, *, brightness: float = 1.0, duration_ms: int = 0) -> None:
        if not 0 <= index < self._count:
            raise ParameterError(f"{self.what}: LED {index + 1} does not exist; the dome has {self._count} LEDs")
        if not 0 < brightness <= 1:
            raise ParameterError(f"{self.what}: brightness={brightness!r} must be in (0, 1]")
        level = max(1, round(brightness * self._max))
        self._out(REQ_LED_ON, index, level, DURATION.pack(int(duration_ms)))

    def all_off(self) -> None:
        self._out(REQ_ALL_OFF, 0, 0)

    def status(self) -> DomeStatus:
        state, lit, remaining, fault = STATUS.unpack(bytes(self._in(REQ_GET_STATUS, 0, 0, STATUS.size)))
        return DomeStatus(STATES.get(state, f"unknown ({state})"), None if lit == NO_LED else int(lit),
                          int(remaining), FAULTS.get(fault, f"code {fault}"))

    def close(self) -> None:
        if self.dev is not None:
            release(self.dev)
            self.dev = None


# --------------------------------------------------------------------------------------------------
# dome files


class DomeConfig(BaseModel):
    """A dome file (TOML): the dome's name, USB ids, LED calibration and how to fire the LEDs."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(..., min_length=1)
    calibration: str = Field(..., description="the .lp of the LED directions, in LED order")
    vendor_id: int = Field(DEFAULT_VENDOR_ID, ge=0, le=0xFFFF)
    product_id: int = Field(DEFAULT_PRODUCT_ID, ge=0, le=0xFFFF)
    brightness: float = Field(1.0, gt=0, le=1)
    duration_ms: int = Field(0, ge=0)
    settle_ms: int = Field(20, ge=0)
    gains: list[float | tuple[float, float, float]] | None = None
    notes: str = ""


@dataclass
class Dome:
    """A loaded dome file: the config, its path and the LED directions ``(led, 3)``."""

    config: DomeConfig
    path: Path
    directions: np.ndarray

    @property
    def name(self) -> str:
        return self.config.name

    def gains_for(self, leds: list[int]) -> list | None:
        g = self.config.gains
        return None if g is None else [g[i] for i in leds]

    def driver(self, backend=None) -> UsbDome:
        return UsbDome(vendor_id=self.config.vendor_id, product_id=self.config.product_id, backend=backend,
                       name=self.name)


def load_dome(path: str | Path) -> Dome:
    """Read and check a dome file and its calibration ``.lp``.

    Raises :class:`ParameterError` naming the file and key.
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParameterError(f"--dome {path}: no such file; give the dome's TOML file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ParameterError(f"{path}: not a TOML dome file: {exc}") from None
    try:
        config = DomeConfig.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        key = ".".join(str(p) for p in first["loc"]) or "(top)"
        raise ParameterError(f"{path}: {key}: {first['msg']}") from None
    lp = (path.parent / config.calibration).resolve()
    if not lp.is_file():
        raise ParameterError(f"{path}: calibration: {lp} does not exist; give the .lp of the LED directions")
    lights = read_lp(lp)
    lights.raise_problems()
    if config.gains is not None and len(config.gains) != len(lights.names):
        raise ParameterError(f"{path}: gains: {len(config.gains)} values for the {len(lights.names)} LEDs of {lp.name}")
    return Dome(config=config, path=path, directions=lights.lights)


def write_dome(path: str | Path, name: str, directions: np.ndarray, **fields) -> Path:
    """Write a dome file and its calibration ``.lp`` (``<stem>.lp`` beside it)."""
    path = Path(path)
    lp = path.with_suffix(".lp")
    write_lp(lp, [f"led{i + 1:03d}" for i in range(len(directions))], directions)
    lines = [f'name = "{name}"', f'calibration = "{lp.name}"']
    for key, value in fields.items():
        if isinstance(value, str):
            lines.append(f'{key} = "{value}"')
        elif isinstance(value, (list, tuple)):
            lines.append(f"{key} = {list(map(float, value)) if not isinstance(value[0], (list, tuple)) else [list(map(float, v)) for v in value]}")
        else:
            lines.append(f"{key} = {value}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def wait_settled(config: DomeConfig) -> None:
    """Let the LED reach its output before the shutter opens."""
    if config.settle_ms:
        time.sleep(config.settle_ms / 1000)
