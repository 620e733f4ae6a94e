"""The built-in device URL schemes, registered in :mod:`drivers.registry`.

One registration each: ``vn100``, ``vn100+binary``, ``csv+serial``, ``sim``, ``file``.
The device modules are imported only when a device is opened (or a parameter that needs
them is parsed), so parsing URLs stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from drivers.base import Device, DeviceUrlError
from drivers.registry import (
    Address,
    Param,
    Scheme,
    boolean,
    choice,
    float_range,
    floats,
    int_range,
    register,
    register_serial_protocol,
)

if TYPE_CHECKING:
    from drivers.url import DeviceSpec

__all__: list[str] = []


# -- VectorNav VN-100 ---------------------------------------------------------------------
def _vn_bauds() -> tuple:
    from drivers.vn100_ascii import BAUD_RATES

    return BAUD_RATES


def _vn_ascii_rates() -> tuple:
    from drivers.vn100_ascii import ASCII_RATES_HZ

    return ASCII_RATES_HZ


def _vn_binary_rate(v: str) -> int:
    from drivers.vn100_binary import IMU_RATE_HZ

    x = int_range(1, IMU_RATE_HZ)(v)
    if IMU_RATE_HZ % x:
        raise ValueError(f"{x} Hz is not {IMU_RATE_HZ} Hz / an integer divisor "
                         "(e.g. 800, 400, 200, 100, 50, 40, 25, 20, 10)")
    return x


_VN_COMMON = (
    Param("baud", choice(_vn_bauds), "baud rate of the port", default=115200),
    Param("timeout", float_range(0.05, 30.0), "command reply timeout, s", default=1.0),
    Param("checksum", choice(("8", "16", "none")), "checksum appended to commands: 8-bit XOR, 16-bit CRC or none",
          default="8"),
)


def _vn100(binary: bool):  # noqa: ANN202
    def make(spec: DeviceSpec):  # noqa: ANN202
        from drivers.vn100 import Vn100Protocol

        return Vn100Protocol(binary=binary, rate_hz=spec.value("rate"), output=spec.value("output"),  # type: ignore[arg-type]
                             command_timeout_s=spec.value("timeout"), checksum=spec.value("checksum"))  # type: ignore[arg-type]

    return make


def _vn100_device(url, link, protocol):  # noqa: ANN001, ANN202
    from drivers.vn100 import Vn100Device

    return Vn100Device(url, link, protocol)


register_serial_protocol(
    "vn100", _vn100(binary=False),
    params=(*_VN_COMMON,
            Param("rate", choice(_vn_ascii_rates), "configure the ASCII output rate, Hz (register 7): "
                  "1 2 4 5 10 20 25 40 50 100 200"),
            Param("output", choice(("imu", "ymr", "qmr", "mar")), "configure the ASCII output (register 6): imu "
                  "(VNIMU, uncompensated, recommended), ymr, qmr, mar")),
    example="vn100:///dev/ttyUSB0?baud=115200&rate=200&output=imu",
    aliases=("vn100+ascii",),
    summary="VectorNav VN-100, ASCII output",
    device=_vn100_device,
)

register_serial_protocol(
    "vn100+binary", _vn100(binary=True),
    params=(*_VN_COMMON,
            Param("rate", _vn_binary_rate, "configure the binary output rate, Hz: 800 / divisor"),
            Param("output", choice(("imu", "imu_quat")), "configure binary output 1 (register 75): imu "
                  "(TimeStartup, uncompensated mag/accel/gyro, temperature, pressure) or imu_quat (+ quaternion)")),
    example="vn100+binary:///dev/ttyUSB0?baud=921600",
    summary="VectorNav VN-100, binary output",
    device=_vn100_device,
)


# -- comma-separated lines ------------------------------------------------------------------
def _columns(v: str) -> tuple[str, ...]:
    from drivers.csv_serial import parse_columns

    return parse_columns(v)


def _csv(spec: DeviceSpec):  # noqa: ANN202
    from drivers.csv_serial import CsvProtocol

    return CsvProtocol(columns=spec.value("columns"), rate_hz=spec.value("rate"))  # type: ignore[arg-type]


register_serial_protocol(
    "csv+serial", _csv,
    params=(Param("baud", int_range(50, 4_000_000), "baud rate", default=115200),
            Param("columns", _columns, "column names in order, e.g. t,gx,gy,gz,ax,ay,az,mx,my,mz[,temp,pres,_]"),
            Param("rate", float_range(0.0, 100_000.0, lo_open=True), "nominal sample rate, Hz (time-gap detection only)")),
    example="csv+serial:///dev/ttyACM0?baud=115200&columns=t,gx,gy,gz,ax,ay,az,mx,my,mz",
    summary="one comma-separated line per sample (microcontrollers)",
)


# -- the simulator --------------------------------------------------------------------------
def _scenarios() -> tuple:
    from drivers.sim import SCENARIOS

    return tuple(SCENARIOS)


# URL key -> SimSettings field (the simulator's own defaults apply when a key is absent)
_SIM_FIELDS = {"rate": "rate_hz", "mag_rate": "mag_rate_hz", "seed": "seed", "scenario": "scenario",
               "hard_iron": "hard_iron_uT", "field": "field_strength_uT", "dip": "dip_deg",
               "declination": "declination_deg", "temp": "temp_start_C", "temp_ramp": "temp_ramp_C_per_s"}


def _sim_default(field: str):  # noqa: ANN202
    """The simulator's own default of a SimSettings field (written once, there)."""

    def get() -> object:
        from drivers.sim import SimSettings

        return getattr(SimSettings(), field)

    return get


def _open_sim(spec: DeviceSpec) -> Device:
    from drivers.sim import SimSettings
    from drivers.sim_device import SimDevice

    p = spec.params
    kw: dict[str, object] = {attr: p[k] for k, attr in _SIM_FIELDS.items() if k in p}
    if "soft_iron" in p:
        v = p["soft_iron"]
        kw["soft_iron_C"] = (tuple(v[0:3]), tuple(v[3:6]), tuple(v[6:9]))  # type: ignore[index]
    try:
        settings = SimSettings(**kw)  # type: ignore[arg-type]
    except ValueError as e:
        raise DeviceUrlError(f"{spec.url!r}: {e}") from None
    if spec.value("realism"):
        settings = settings.with_realism()
    if spec.value("tempco"):
        settings = settings.with_temperature_dependence()
    if not spec.value("noise"):
        settings = settings.without_noise()
    return SimDevice(spec.url, settings, realtime=spec.value("realtime"), duration_s=spec.value("duration"),  # type: ignore[arg-type]
                     release_s=spec.value("release") / 1000.0)  # type: ignore[operator]


register(Scheme(
    "sim", Address.NONE,
    (
        Param("rate", float_range(1.0, 10_000.0), "sample rate, Hz", default_from=_sim_default("rate_hz")),
        Param("mag_rate", float_range(0.0, 10_000.0, lo_open=True), "magnetometer rate, Hz (default: every sample)"),
        Param("seed", int_range(0, 2**63 - 1), "random seed", default_from=_sim_default("seed")),
        Param("scenario", choice(_scenarios), "motion scenario", default_from=_sim_default("scenario")),
        Param("hard_iron", floats(3), "hard-iron offset b, uT, as bx,by,bz"),
        Param("soft_iron", floats(9), "soft-iron matrix C of M = C (H - b), 9 numbers row-major, symmetric positive "
              "definite"),
        Param("field", float_range(0.0, 1000.0, lo_open=True), "Earth field strength, uT",
              default_from=_sim_default("field_strength_uT")),
        Param("dip", float_range(-90.0, 90.0), "inclination, deg", default_from=_sim_default("dip_deg")),
        Param("declination", float_range(-180.0, 180.0), "declination, deg",
              default_from=_sim_default("declination_deg")),
        Param("temp", float_range(-100.0, 200.0), "start temperature, deg C", default_from=_sim_default("temp_start_C")),
        Param("temp_ramp", float_range(-10.0, 10.0), "temperature ramp, deg C per s (default 0; temp_ramp and "
              "temp_sweep scenarios: their own)"),
        Param("tempco", boolean, "cubic temperature dependence of every coefficient of every sensor on/off: "
              "SimSettings.with_temperature_dependence()", default=False),
        Param("noise", boolean, "sensor noise on/off", default=True),
        Param("realism", boolean, "real-sensor errors on/off: SimSettings.with_realism(), i.e. scale/misalignment, "
              "bias instability, 10 ms magnetometer delay at half rate (unless mag_rate is given), quantisation, "
              "room field, light vibration", default=False),
        Param("realtime", boolean, "pace samples in real time", default=True),
        Param("release", float_range(0.0, 1000.0), "real time: release the samples due together every this many "
              "ms, as a USB-serial adapter's latency timer would (0: each at its own time)", default=20.0),
        Param("duration", float_range(0.0, 1e9, lo_open=True), "end of data after this many simulated seconds "
              "(default: never)"),
    ),
    _open_sim,
    example="sim://?rate=200&seed=1&scenario=mixed&hard_iron=10,-5,3&realtime=1",
    summary="built-in simulated IMU",
))


# -- recordings -----------------------------------------------------------------------------
def _open_file(spec: DeviceSpec) -> Device:
    from drivers.file_device import FileDevice

    return FileDevice(spec.url, spec.port, realtime=spec.value("realtime"), speed=spec.value("speed"))  # type: ignore[arg-type]


register(Scheme(
    "file", Address.PATH,
    (
        Param("realtime", boolean, "pace by the recorded timestamps (0: as fast as possible)", default=False),
        Param("speed", float_range(0.0, 1000.0, lo_open=True), "playback speed factor with realtime=1", default=1.0),
    ),
    _open_file,
    example="file://recording.csv?realtime=1",
    summary="replay of a recording (file:///abs/path.csv for absolute paths)",
))
