"""Devices: bytes in, :class:`~drivers.sample.Sample` out.

``open_device(url)`` is the one way to get a device; see :mod:`drivers.url` for the URL
syntax, :mod:`drivers.registry` for the table of schemes (and how to add one) and
:mod:`drivers.base` for the :class:`Device` contract.  Drivers know nothing of filters.
"""

from __future__ import annotations

from drivers.base import (
    Device,
    DeviceClosed,
    DeviceContentError,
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
    "DeviceContentError",
    "DeviceUrlError",
    "DeviceNotConnected",
    "NotSupportedError",
    "ParseError",
    "Sample",
    "TimeFlags",
]


def open_device(url: str) -> Device:
    """Open the device a URL names, through its scheme in :mod:`drivers.registry`.

    Raises:
        DeviceUrlError: unknown scheme or bad parameter (the message lists what is accepted).
        DeviceOpenError: the port or file cannot be opened (only at this first attempt;
            later losses are retried by the device).
    """
    spec = parse_device_url(url)
    return spec.scheme.open(spec)
