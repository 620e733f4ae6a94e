"""The VectorNav VN-100 on a serial port: streaming, commands, magnetometer calibration.

``vn100://`` streams ASCII sentences (:mod:`drivers.vn100_ascii`), ``vn100+binary://``
binary packets (:mod:`drivers.vn100_binary`); command replies are ASCII in both modes.
:class:`Vn100Protocol` does the parsing and the commands; :class:`Vn100Device` is the
:class:`~drivers.serial_device.SerialDevice` that runs it and offers its commands as
methods (both schemes are registered in :mod:`drivers.schemes`).

Configuration is sent only when the URL asks for it (``rate=``, ``output=``), after every
(re)connect (a power-cycled VN-100 comes back with its saved settings), from a helper
thread so that streaming never waits for it.  A device that does not answer (a
listen-only tap on the TX line) still streams: a warning is logged and
``config_no_response`` counted.

Registers used (VN-100 user manual UM001):

====  =========================================================================
6     async data output type (ASCII): 0 off, 8 VNQMR, 13 VNMAR, 14 VNYMR, 19 VNIMU
7     async data output frequency, Hz: 1 2 4 5 10 20 25 40 50 100 200
23    magnetometer compensation: C (3x3, row-major), then b (Gauss): M = C (H - b)
25    accelerometer compensation: C (3x3, row-major), then B (m/s^2): X = C (A - B)
44    magnetometer calibration control (real-time HSI): mode, output, converge rate
47    calculated magnetometer calibration (the real-time HSI estimate): C, b
75    binary output 1: async mode, rate divisor (of 800 Hz), groups, field words (hex)
84    gyro compensation: C (3x3, row-major), then B (rad/s): X = C (G - B)
====  =========================================================================

Registers 25 and 84 (UM001 6.2.2 "Accelerometer Compensation", p. 82, and 6.2.3 "Gyro
Compensation", p. 83, read in the VN-100 user manual; 48 bytes each, example command
``$VNRRG,25,1,0,0,0,1,0,0,0,1,0,0,0``: twelve floats, ``C[0,0]..C[2,2]`` then ``B[0..2]``, the
compensated reading ``C (reading - B)``) hold constants on top of the factory calibration:
our linear model ``A diag(1/s) (reading - bias)`` goes in as ``C = A diag(1/s)``,
``B = bias``; a model that depends on temperature cannot be written (the daemon refuses
it). They act on the compensated outputs (``$VNYMR``, ``$VNQMR``, ``$VNMAR``, the binary
Accel/AngularRate fields). Whether they also act on the uncompensated ``$VNIMU`` and
UncompAccel/UncompGyro that ``output=imu`` streams the manual does not say (4.6.4: UncompGyro
is "compensated by the static calibration (individual factory calibration stored in
flash)", not by the onboard filter's dynamic bias); the fake VN-100 applies them to the
compensated outputs only. Should a device apply them to its uncompensated outputs too, the
daemon's correction of the same model would come on top: after writing them, run the
daemon on a file without those models.

``$VNWNV`` saves the current settings to flash.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np

from calib.linear import LinearSensorModel
from calib.model import HardSoftIron
from drivers.base import DeviceClosed, DeviceNotConnected, ParseError
from drivers.framing import LineFramer
from drivers.sample import Sample
from drivers.serial_device import Protocol, ProtocolContext, SerialDevice
from drivers.units import GAUSS_TO_UT
from drivers.vn100_ascii import (
    ASYNC_OUTPUT_TYPES,
    MAX_SENTENCE_BYTES,
    VnResponse,
    cmd_read_register,
    cmd_write_register,
    cmd_write_settings,
    parse_sentence,
)
from drivers.vn100_binary import BINARY_OUTPUTS, IMU_RATE_HZ, BinaryDecoder

__all__ = ["Vn100Device", "Vn100Protocol", "VnCommandError", "VnCommandTimeout", "HsiControl", "REG"]

log = logging.getLogger(__name__)


class REG:
    """Register ids."""

    MODEL = 1
    SERIAL_NUMBER = 3
    FIRMWARE = 4
    ASYNC_TYPE = 6
    ASYNC_RATE = 7
    MAG_COMPENSATION = 23
    ACCEL_COMPENSATION = 25
    HSI_CONTROL = 44
    HSI_ESTIMATE = 47
    BINARY_OUTPUT_1 = 75
    GYRO_COMPENSATION = 84


class VnCommandError(RuntimeError):
    """The device answered a command with ``$VNERR``."""

    def __init__(self, code: int | None, message: str) -> None:
        super().__init__(message)
        self.code = code


class VnCommandTimeout(TimeoutError):
    """No reply to a command within the timeout."""


@dataclass(frozen=True)
class HsiControl:
    """Register 44.  ``mode``: 0 off, 1 run, 2 reset.  ``output``: 1 onboard HSI not
    applied to the magnetic outputs, 3 applied.  ``converge_rate``: 1 (slow, ~60-90 s) to
    5 (fast, ~15-20 s)."""

    mode: int
    output: int
    converge_rate: int


@dataclass
class _Pending:
    kind: str
    register: int | None
    event: threading.Event
    response: VnResponse | None = None


class Vn100Protocol(Protocol):
    """The VN-100 protocol (ASCII or binary output, ASCII commands) behind a :class:`SerialDevice`.

    Args:
        binary: decode binary packets (else ASCII sentences).
        rate_hz: output rate to configure (None: leave the device as it is).
        output: output to configure: ASCII ``imu`` / ``ymr`` / ``qmr`` / ``mar``, binary
            ``imu`` / ``imu_quat`` (None: leave as it is).
        command_timeout_s: how long to wait for a reply.
        checksum: checksum appended to commands: ``"8"``, ``"16"`` or ``"none"``.
    """

    COUNTERS = ("device_errors", "config_no_response", "config_errors")
    BINARY_COUNTERS = COUNTERS + BinaryDecoder.COUNTERS + ("ascii_data_ignored",)

    def __init__(
        self,
        binary: bool = False,
        rate_hz: float | None = None,
        output: str | None = None,
        command_timeout_s: float = 1.0,
        checksum: str = "8",
    ) -> None:
        self.binary = binary
        self.name = "vn100-binary" if binary else "vn100"
        self.counters = self.BINARY_COUNTERS if binary else self.COUNTERS
        self.rate_hz = rate_hz
        self._rate_cfg = rate_hz
        self._output_cfg = output
        self._timeout = command_timeout_s
        self._checksum = checksum
        self._cmd_lock = threading.Lock()
        self._pending: _Pending | None = None
        self._framer: LineFramer | None = None
        self._decoder: BinaryDecoder | None = None

    def attach(self, ctx: ProtocolContext) -> None:
        super().attach(ctx)
        if self.binary:
            self._decoder = BinaryDecoder(on_text=self._on_text_line, counters=ctx.counters, drops=ctx.drops)
        else:
            self._framer = LineFramer(MAX_SENTENCE_BYTES, ctx.counters, start=b"$")

    # -- stream --------------------------------------------------------------------------
    def on_connect(self) -> None:
        if self._rate_cfg is not None or self._output_cfg is not None:
            threading.Thread(target=self._configure, name=f"{self.name}-config", daemon=True).start()

    def reset(self) -> None:
        if self._framer is not None:
            self._framer.reset()
        if self._decoder is not None:
            self._decoder.reset()

    def feed(self, data: bytes, t_arrival: float) -> list[Sample]:
        if self._decoder is not None:
            return self._decoder.feed(data, t_arrival)
        out: list[Sample] = []
        for line in self._framer.feed(data):  # type: ignore[union-attr]
            if line.count(b"$") > 1 or not line.startswith(b"$"):
                # resynchronise on the last '$': what precedes it is noise or a cut sentence
                head, sep, tail = line.rpartition(b"$")
                if not sep:
                    self._parse(line)  # not a sentence at all: dropped, counted under its reason
                    continue
                if head.strip():
                    self._parse(head)  # noise or a cut sentence: dropped, counted under its reason
                if not tail:
                    continue
                line = b"$" + tail
            r = self._parse(line)
            if isinstance(r, Sample):
                out.append(r)
        return out

    def _on_text_line(self, line: bytes) -> None:
        r = self._parse(line)
        if isinstance(r, Sample):  # ASCII async output while in binary mode: not mixed in
            self.ctx.counters.inc("ascii_data_ignored")

    def _parse(self, line: bytes) -> Sample | VnResponse | None:
        try:
            r = parse_sentence(line)
        except ParseError as e:
            self.ctx.drops.parse_error(e, line)
            return None
        if isinstance(r, VnResponse):
            self._deliver(r)
        return r

    # -- commands ------------------------------------------------------------------------
    def _deliver(self, r: VnResponse) -> None:
        p = self._pending
        if r.kind == "ERR":
            self.ctx.counters.inc("device_errors")
            self.ctx.rlog.warning(f"err{r.error_code}", "%s: device reports error %s (%s)", self.name,
                                  r.error_code, r.error_name)
        if p is None:
            return
        if r.kind == "ERR" or (r.kind == p.kind and (p.register is None or r.register == p.register)):
            p.response = r
            p.event.set()

    def _command(self, line: bytes, kind: str, register: int | None, timeout_s: float | None) -> VnResponse:
        timeout = self._timeout if timeout_s is None else timeout_s
        closed = self.ctx.is_closed
        with self._cmd_lock:
            if closed():
                raise DeviceClosed(f"{self.name} is closed")
            p = _Pending(kind, register, threading.Event())
            self._pending = p
            try:
                self.ctx.write(line)
                answered = p.event.wait(timeout)
            finally:
                self._pending = None
        if closed():
            raise DeviceClosed(f"{self.name} is closed")
        text = line.decode(errors="replace").strip()
        if not answered or p.response is None:
            raise VnCommandTimeout(f"{self.name}: no reply to {text!r} within {timeout:g} s")
        r = p.response
        if r.kind == "ERR":
            raise VnCommandError(r.error_code, f"{self.name}: {text!r} answered with error {r.error_code} ({r.error_name})")
        return r

    def on_close(self) -> None:
        p = self._pending
        if p is not None:
            p.event.set()

    def read_register(self, reg: int, timeout_s: float | None = None) -> tuple[str, ...]:
        """``$VNRRG``: the register's fields as text."""
        return self._command(cmd_read_register(reg, self._checksum), "RRG", reg, timeout_s).values

    def write_register(self, reg: int, values: list[str] | tuple[str, ...], timeout_s: float | None = None) -> tuple[str, ...]:
        """``$VNWRG``: write the fields; returns what the device echoed."""
        return self._command(cmd_write_register(reg, values, self._checksum), "WRG", reg, timeout_s).values

    def save_settings(self, timeout_s: float | None = None) -> None:
        """``$VNWNV``: store the current settings in flash (takes the device a moment)."""
        self._command(cmd_write_settings(self._checksum), "WNV", None, 3.0 if timeout_s is None else timeout_s)

    def set_async_output(self, output: str | None = None, rate_hz: float | None = None) -> str:
        """Configure the output type and/or rate (ASCII: registers 6, 7; binary: 75)."""
        done = []
        if self.binary:
            done.append(self._configure_binary(output, rate_hz))
        else:
            if output is not None:
                code = ASYNC_OUTPUT_TYPES[output]
                self.write_register(REG.ASYNC_TYPE, [str(code)])
                done.append(f"register 6 = {code} ({output})")
            if rate_hz is not None:
                self.write_register(REG.ASYNC_RATE, [str(int(rate_hz))])
                done.append(f"register 7 = {int(rate_hz)} Hz")
        return "; ".join(done)

    def _configure_binary(self, output: str | None, rate_hz: float | None) -> str:
        if output is not None:
            layout = BINARY_OUTPUTS[output]
            groups = sum(1 << g for g in layout)
            words = [f"{sum(1 << b for b in layout[g]):04X}" for g in sorted(layout)]
            divisor = IMU_RATE_HZ // int(rate_hz) if rate_hz is not None else 4
            self.write_register(REG.ASYNC_TYPE, ["0"])  # ASCII async off: binary only
            self.write_register(REG.BINARY_OUTPUT_1, ["3", str(divisor), f"{groups:02X}", *words])
            return f"register 6 = 0, register 75 = {output} at {IMU_RATE_HZ / divisor:g} Hz"
        if rate_hz is not None:
            cur = list(self.read_register(REG.BINARY_OUTPUT_1))
            if len(cur) < 3:
                raise VnCommandError(None, f"{self.name}: unexpected register 75 contents {cur!r}")
            cur[1] = str(IMU_RATE_HZ // int(rate_hz))
            self.write_register(REG.BINARY_OUTPUT_1, cur)
            return f"register 75 rate divisor = {cur[1]}"
        return ""

    def _configure(self) -> None:
        try:
            what = self.set_async_output(self._output_cfg, self._rate_cfg)
            log.info("%s: configured: %s", self.name, what)
        except VnCommandTimeout as e:
            self.ctx.counters.inc("config_no_response")
            log.warning("%s: %s; the device does not answer (listen-only tap?): streaming what it sends "
                        "without configuring it", self.name, e)
        except VnCommandError as e:
            self.ctx.counters.inc("config_errors")
            log.error("%s: configuration refused: %s", self.name, e)
        except (DeviceClosed, DeviceNotConnected):
            pass

    # -- magnetometer calibration --------------------------------------------------------
    def _read_12(self, reg: int) -> np.ndarray:
        """A register of 12 numbers (a 3x3 matrix row-major, then a 3-vector)."""
        vals = self.read_register(reg)
        try:
            p = np.array([float(v) for v in vals], dtype=float)
        except ValueError:
            raise VnCommandError(None, f"{self.name}: register {reg} is not 12 numbers: {vals!r}") from None
        if p.shape != (12,):
            raise VnCommandError(None, f"{self.name}: register {reg} has {p.size} values, expected 12")
        return p

    def _read_cal(self, reg: int) -> HardSoftIron:
        p = self._read_12(reg)
        p[9:] *= GAUSS_TO_UT
        return HardSoftIron.from_params(p)

    def read_mag_compensation(self) -> HardSoftIron:
        """Register 23 as a calibration (b converted to uT)."""
        return self._read_cal(REG.MAG_COMPENSATION)

    def read_hsi_estimate(self) -> HardSoftIron:
        """Register 47: the device's own real-time hard/soft-iron estimate (b in uT)."""
        return self._read_cal(REG.HSI_ESTIMATE)

    def read_hsi_control(self) -> HsiControl:
        v = self.read_register(REG.HSI_CONTROL)
        if len(v) != 3:
            raise VnCommandError(None, f"{self.name}: register 44 has {len(v)} values, expected 3")
        return HsiControl(*(int(x) for x in v))

    def write_hsi_control(self, ctl: HsiControl) -> HsiControl:
        if ctl.mode not in (0, 1, 2) or ctl.output not in (1, 3) or not 1 <= ctl.converge_rate <= 5:
            raise ValueError(f"invalid HSI control {ctl}: mode 0/1/2, output 1/3, converge rate 1-5")
        v = self.write_register(REG.HSI_CONTROL, [str(ctl.mode), str(ctl.output), str(ctl.converge_rate)])
        return HsiControl(*(int(x) for x in v))

    def write_mag_compensation(self, cal: HardSoftIron) -> tuple[str, ...]:
        """Write register 23 (b converted uT -> Gauss); returns the device's echo."""
        p = cal.params().astype(float)
        p[9:] /= GAUSS_TO_UT
        return self.write_register(REG.MAG_COMPENSATION, [f"{x:+.6f}" for x in p])

    def read_compensation(self, reg: int) -> tuple[np.ndarray, np.ndarray]:
        """Register 25 (accelerometer) or 84 (gyro): ``(C, B)`` of ``C (reading - B)``."""
        if reg not in (REG.ACCEL_COMPENSATION, REG.GYRO_COMPENSATION):
            raise ValueError(f"register {reg} is not a compensation register (25 accelerometer, 84 gyro)")
        p = self._read_12(reg)
        return p[:9].reshape(3, 3), p[9:]

    def write_compensation(self, reg: int, model: LinearSensorModel) -> tuple[str, ...]:
        """Write ``model`` into register 25 (accelerometer, bias m/s^2) or 84 (gyro, bias
        rad/s) as ``C = A diag(1/s)``, ``B = bias``; returns the device's echo."""
        if reg not in (REG.ACCEL_COMPENSATION, REG.GYRO_COMPENSATION):
            raise ValueError(f"register {reg} is not a compensation register (25 accelerometer, 84 gyro)")
        p = np.concatenate([model.matrix.reshape(-1), model.bias])
        return self.write_register(reg, [f"{x:+.6f}" for x in p])

    @staticmethod
    def _echo_verdict(echo: tuple[str, ...], sent: np.ndarray) -> str:
        try:
            back = np.array([float(v) for v in echo], dtype=float)
        except ValueError:
            back = np.array([])
        if back.shape == sent.shape and np.allclose(back, sent, atol=2e-6, rtol=1e-5):
            return "the device echoed the values written"
        return f"the device echoed different values: {','.join(echo)}"

    def write_imu_calibration(self, mag: HardSoftIron | None, gyro: LinearSensorModel | None = None,
                              accel: LinearSensorModel | None = None, save: bool = False) -> str:
        """Write the magnetometer (register 23), gyro (84) and accelerometer (25)
        compensation, each one given, then optionally save to flash ($VNWNV).

        Returns a summary of what the device answered. Raises :class:`VnCommandTimeout`,
        :class:`VnCommandError` or :class:`~drivers.base.DeviceNotConnected`.
        """
        parts = []
        if mag is not None:
            parts.append(self._write_mag(mag))
        for reg, what, unit, model in ((REG.GYRO_COMPENSATION, "gyro", "rad/s", gyro),
                                       (REG.ACCEL_COMPENSATION, "accelerometer", "m/s^2", accel)):
            if model is None:
                continue
            echo = self.write_compensation(reg, model)
            sent = np.array([float(f"{x:+.6f}") for x in np.concatenate([model.matrix.reshape(-1), model.bias])])
            b = model.bias
            parts.append(f"{self.name}: register {reg} ({what}) written (C = {np.array2string(model.matrix, precision=5)}, "
                         f"B = [{b[0]:.6f}, {b[1]:.6f}, {b[2]:.6f}] {unit}); {self._echo_verdict(echo, sent)}")
        if not parts:
            raise ValueError("nothing to write: no magnetometer, gyro or accelerometer calibration given")
        summary = "; ".join(parts)
        if save:
            self.save_settings()
            summary += "; saved to flash ($VNWNV acknowledged)"
        else:
            summary += "; not saved to flash (lost at power-off)"
        return summary

    def write_mag_calibration(self, cal: HardSoftIron, save: bool = False) -> str:
        """Write ``cal`` into register 23 and optionally save to flash ($VNWNV).

        Returns a human-readable summary of what the device answered.  Raises
        :class:`VnCommandTimeout`, :class:`VnCommandError` or
        :class:`~drivers.base.DeviceNotConnected`.
        """
        return self.write_imu_calibration(cal, save=save)

    def _write_mag(self, cal: HardSoftIron) -> str:
        """Register 23 written and checked; what the device answered."""
        echo = self.write_mag_compensation(cal)
        sent = cal.params().astype(float)
        sent[9:] /= GAUSS_TO_UT
        b = cal.b_uT
        return (f"{self.name}: register 23 written (C = {np.array2string(cal.C, precision=5)}, "
                f"b = [{b[0]:.3f}, {b[1]:.3f}, {b[2]:.3f}] uT); {self._echo_verdict(echo, sent)}")


class Vn100Device(SerialDevice):
    """A VN-100 on a serial link: a :class:`SerialDevice` with a :class:`Vn100Protocol`,
    whose commands it offers as its own methods.

    Args:
        url: the device URL.
        link: the port.
        protocol: the VN-100 protocol (ASCII or binary).
    """

    protocol: Vn100Protocol

    @property
    def binary(self) -> bool:
        return self.protocol.binary

    def read_register(self, reg: int, timeout_s: float | None = None) -> tuple[str, ...]:
        return self.protocol.read_register(reg, timeout_s)

    def write_register(self, reg: int, values: list[str] | tuple[str, ...], timeout_s: float | None = None) -> tuple[str, ...]:
        return self.protocol.write_register(reg, values, timeout_s)

    def save_settings(self, timeout_s: float | None = None) -> None:
        self.protocol.save_settings(timeout_s)

    def set_async_output(self, output: str | None = None, rate_hz: float | None = None) -> str:
        return self.protocol.set_async_output(output, rate_hz)

    def read_mag_compensation(self) -> HardSoftIron:
        return self.protocol.read_mag_compensation()

    def read_hsi_estimate(self) -> HardSoftIron:
        return self.protocol.read_hsi_estimate()

    def read_hsi_control(self) -> HsiControl:
        return self.protocol.read_hsi_control()

    def write_hsi_control(self, ctl: HsiControl) -> HsiControl:
        return self.protocol.write_hsi_control(ctl)

    def write_mag_compensation(self, cal: HardSoftIron) -> tuple[str, ...]:
        return self.protocol.write_mag_compensation(cal)

    def write_mag_calibration(self, cal: HardSoftIron, save: bool = False) -> str:
        return self.protocol.write_mag_calibration(cal, save)

    def read_compensation(self, reg: int) -> tuple[np.ndarray, np.ndarray]:
        return self.protocol.read_compensation(reg)

    def write_compensation(self, reg: int, model: LinearSensorModel) -> tuple[str, ...]:
        return self.protocol.write_compensation(reg, model)

    def write_imu_calibration(self, mag: HardSoftIron | None, gyro: LinearSensorModel | None = None,
                              accel: LinearSensorModel | None = None, save: bool = False) -> str:
        return self.protocol.write_imu_calibration(mag, gyro, accel, save)

