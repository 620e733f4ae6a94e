"""Devices: bytes in, :class:`~drivers.sample.Sample` out.

``open_device(url)`` is the one way to get a device; see :mod:`drivers.url` for the URL
syntax and :mod:`drivers.base` for the :class:`Device` contract.  Drivers know nothing of
filters.
"""

from __future__ import annotations

from drivers.base import (
    Device,
    DeviceClosed,
    DeviceNotConnected,
    DeviceOpenError,
    DeviceUrlError,
    NotSupportedError,
    ParseError,
)
from drivers.sample import Sample, TimeFlags
from drivers.url import DeviceSpec, parse_device_url

__all__ = [
    "open_device",
    "parse_device_url",
    "DeviceSpec",
    "Device",
    "DeviceClosed",
    "DeviceOpenError",
    "DeviceUrlError",
    "DeviceNotConnected",
    "NotSupportedError",
    "ParseError",
    "Sample",
    "TimeFlags",
]


def open_device(url: str) -> Device:
    """Open the device a URL names.

    Raises:
        DeviceUrlError: unknown scheme or bad parameter (the message lists what is accepted).
        DeviceOpenError: the port or file cannot be opened (only at this first attempt;
            later losses are retried by the device).
    """
    spec = parse_device_url(url)
    p = spec.params
    if spec.kind in ("vn100", "vn100+binary"):
        from drivers.vn100 import Vn100Device

        return Vn100Device(
            url,
            spec.port,  # type: ignore[arg-type]
            baud=p.get("baud", 115200),  # type: ignore[arg-type]
            binary=spec.kind == "vn100+binary",
            rate_hz=p.get("rate"),  # type: ignore[arg-type]
            output=p.get("output"),  # type: ignore[arg-type]
            command_timeout_s=p.get("timeout", 1.0),  # type: ignore[arg-type]
            checksum=p.get("checksum", "8"),  # type: ignore[arg-type]
        )
    if spec.kind == "csv+serial":
        from drivers.csv_serial import CsvSerialDevice

        return CsvSerialDevice(url, spec.port, baud=p.get("baud", 115200), columns=p.get("columns"),  # type: ignore[arg-type]
                               rate_hz=p.get("rate"))  # type: ignore[arg-type]
    if spec.kind == "file":
        from drivers.file_device import FileDevice

        return FileDevice(url, spec.port, realtime=p.get("realtime", False), speed=p.get("speed", 1.0))  # type: ignore[arg-type]
    if spec.kind == "sim":
        return _open_sim(url, p)
    raise DeviceUrlError(f"unhandled device kind {spec.kind!r}")  # unreachable: parse_device_url checks


def _open_sim(url: str, p: dict[str, object]) -> Device:
    from drivers.sim import SimSettings
    from drivers.sim_device import SimDevice

    kw: dict[str, object] = {}
    names = {"rate": "rate_hz", "mag_rate": "mag_rate_hz", "seed": "seed", "scenario": "scenario",
             "hard_iron": "hard_iron_uT", "field": "field_strength_uT", "dip": "dip_deg",
             "declination": "declination_deg", "temp": "temp_start_C"}
    for k, attr in names.items():
        if k in p:
            kw[attr] = p[k]
    if "soft_iron" in p:
        v = p["soft_iron"]
        kw["soft_iron_C"] = (tuple(v[0:3]), tuple(v[3:6]), tuple(v[6:9]))  # type: ignore[index]
    try:
        settings = SimSettings(**kw)  # type: ignore[arg-type]
    except ValueError as e:
        raise DeviceUrlError(f"{url!r}: {e}") from None
    if p.get("realism"):
        settings = settings.with_realism()
    if p.get("noise") is False:
        settings = settings.without_noise()
    return SimDevice(url, settings, realtime=p.get("realtime", True), duration_s=p.get("duration"))  # type: ignore[arg-type]
