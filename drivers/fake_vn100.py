"""A fake VectorNav VN-100 on a pseudo-terminal, for trying the stack without hardware.

It streams real protocol bytes (ASCII sentences with correct checksums and/or binary
packets from :func:`drivers.vn100_binary.encode_packet`) of a simulated IMU
(:mod:`drivers.sim`) in real time into a pty, and answers commands like a device: read /
write registers 1, 3, 4, 5, 6, 7, 23, 25, 44, 47 (read-only), 75, 84, ``$VNWNV`` (save to
"flash"), ``$VNRFS`` (factory settings), ``$VNRST`` (reset), ``$VNASY`` (pause/resume),
with ``$VNERR`` for bad checksums, unknown commands, registers and values.

The driver opens :attr:`FakeVn100.port_path`, a symlink to the pty's slave side, the
way udev's ``/dev/serial/by-id/...`` links name a USB adapter.  :meth:`FakeVn100.unplug`
closes the pty and removes the link (the driver's reads fail, its reopen attempts fail);
:meth:`FakeVn100.replug` creates a new pty and points the same link at it, and the
device "reboots" (registers back to their saved values, TimeStartup from 0), so the
driver's retry-with-backoff and re-configuration are exercised for real.

The compensation registers act as on the device: 23 (magnetometer) on the compensated
magnetometer outputs, 25 (accelerometer) and 84 (gyro), ``X = C (reading - B)``, on the
compensated accelerometer and gyro outputs (``$VNYMR``, ``$VNQMR``, ``$VNMAR``, binary
Accel/AngularRate); the uncompensated ones (``$VNIMU``, UncompAccel/UncompGyro, the
common group's Imu) are the simulator's readings as they are.

Internally the simulator runs at 800 Hz (the VN-100's IMU rate) and outputs are
decimated to the configured rates, so rate changes never disturb the motion.
"""

from __future__ import annotations

import logging
import math
import os
import select
import shutil
import tempfile
import threading
import time
import tty

import numpy as np

from ahrs.quat import quat_to_euler_deg
from drivers.sim import SimChunk, SimSettings, Simulator
from calib.model import HardSoftIron
from drivers.checksum import append_checksum
from drivers.vn100_ascii import (
    ASCII_RATES_HZ,
    ASYNC_OUTPUT_TYPES,
    BAUD_RATES,
    ParseError,
    format_vnimu,
    format_vnmar,
    format_vnqmr,
    format_vnymr,
    verify_checksum,
)
from drivers.units import GAUSS_TO_UT
from drivers.vn100_binary import BINARY_OUTPUTS, FIELDS, IMU_RATE_HZ, encode_packet

__all__ = ["FakeVn100"]

log = logging.getLogger(__name__)

_TICK_S = 0.005
_MAX_PENDING = 1 << 18
PRESSURE_KPA = 101.325

_READ_ONLY = {1, 3, 4, 47}
_ADOR_VALUES = {v for v in ASYNC_OUTPUT_TYPES.values()}
_VN100_GROUPS = {0, 1, 2, 4}


def _f(x: float) -> str:
    return f"{x:+.6f}"


class FakeVn100:
    """A simulated VN-100 behind a pty.

    Args:
        binary: start with binary output 1 on (``imu`` layout) and ASCII output off;
            else ASCII ``$VNIMU`` on.
        rate_hz: initial output rate, Hz (ASCII: a register 7 value; binary: 800 / divisor).
        scenario: :mod:`drivers.sim` scenario.
        seed: simulator seed.
        hard_iron_uT: simulated hard iron (None: the simulator's default).
        soft_iron_C: simulated soft-iron matrix C (None: default).
        ascii_output: initial ASCII output type when not binary (``imu``, ``ymr``, ``qmr``, ``mar``).
        answer_commands: False makes a listen-only device (commands are ignored).
        link_path: where to create the symlink (default: a new temporary directory).
        speed: run the simulated time this many times faster than real time.  Use it
            with ``binary=True``: binary packets carry TimeStartup (device time), whereas
            ASCII samples are stamped with host arrival time by the driver.
    """

    def __init__(
        self,
        binary: bool = False,
        rate_hz: int = 200,
        scenario: str = "tumble",
        seed: int = 1,
        hard_iron_uT: tuple[float, float, float] | None = None,
        soft_iron_C: tuple[tuple[float, ...], ...] | None = None,
        ascii_output: str = "imu",
        answer_commands: bool = True,
        link_path: str | None = None,
        speed: float = 1.0,
    ) -> None:
        if not (math.isfinite(speed) and 0.0 < speed <= 100.0):
            raise ValueError(f"speed must be in (0, 100], got {speed!r}")
        self.speed = float(speed)
        if binary and IMU_RATE_HZ % rate_hz:
            raise ValueError(f"binary rate {rate_hz} Hz must divide {IMU_RATE_HZ} Hz")
        if not binary and rate_hz not in ASCII_RATES_HZ:
            raise ValueError(f"ASCII rate {rate_hz} Hz not in {ASCII_RATES_HZ}")
        kw: dict[str, object] = {"rate_hz": float(IMU_RATE_HZ), "scenario": scenario, "seed": seed}
        if hard_iron_uT is not None:
            kw["hard_iron_uT"] = tuple(hard_iron_uT)
        if soft_iron_C is not None:
            kw["soft_iron_C"] = tuple(tuple(r) for r in soft_iron_C)
        self.settings = SimSettings(**kw)  # type: ignore[arg-type]
        self._sim = Simulator(self.settings)
        self.answer_commands = answer_commands
        self._tmpdir: str | None = None
        if link_path is None:
            self._tmpdir = tempfile.mkdtemp(prefix="fake-vn100-")
            link_path = os.path.join(self._tmpdir, "ttyVN100")
        self.port_path = os.path.abspath(link_path)
        if os.path.lexists(self.port_path) and not os.path.islink(self.port_path):
            # the link replaces whatever is at the path, and is removed on close: never a user's file
            raise FileExistsError(f"{self.port_path} exists and is not a symlink; the fake VN-100 will not replace it")
        layout = BINARY_OUTPUTS["imu"]
        self._factory: dict[int, list[str]] = {
            1: ["VN-100T-FAKE"],
            3: ["0100012345"],
            4: ["2.1.0.0"],
            5: ["115200"],
            6: [str(0 if binary else ASYNC_OUTPUT_TYPES[ascii_output])],
            7: [str(rate_hz if not binary else 40)],
            23: [_f(x) for x in (1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0)],
            25: [_f(x) for x in (1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0)],
            84: [_f(x) for x in (1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0)],
            44: ["0", "1", "5"],
            75: (["1", str(IMU_RATE_HZ // rate_hz), f"{sum(1 << g for g in layout):02X}",
                  *[f"{sum(1 << b for b in layout[g]):04X}" for g in sorted(layout)]]
                 if binary else ["0", "4", "01", "0001"]),
        }
        self.registers: dict[int, list[str]] = {k: list(v) for k, v in self._factory.items()}
        self.flash: dict[int, list[str]] = {k: list(v) for k, v in self._factory.items()}
        self.commands: list[bytes] = []  # every command line received, in order
        self.saves = 0
        self.bytes_dropped = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._pending = bytearray()
        self._inbuf = b""
        self._paused = False
        self._boot_k = 0  # internal sample index at the last power-up
        self._k = 0  # next internal sample index to generate
        self._t0 = 0.0  # host time of internal sample 0
        self._last_mag: np.ndarray | None = None
        self._last_chunk = self._sim.generate(0)
        self._comp = (self._compensation(25), self._compensation(84))

    # -- life cycle ----------------------------------------------------------------------
    def start(self) -> "FakeVn100":
        """Create the pty and the link, start streaming."""
        if self._thread is not None:
            return self
        with self._lock:
            self._plug()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="fake-vn100", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop streaming, close the pty, remove the link (and the temporary directory)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._lock:
            self._unplug()
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> "FakeVn100":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def unplug(self) -> None:
        """Pull the cable: close the pty (the driver's reads fail) and remove the link."""
        with self._lock:
            self._unplug()

    def replug(self) -> None:
        """Plug back in: a new pty behind the same link; the device boots from flash."""
        with self._lock:
            self._unplug()
            self.registers = {k: list(v) for k, v in self.flash.items()}
            self._boot_k = self._k
            self._paused = False
            self._plug()

    def true_calibration(self) -> HardSoftIron:
        """The simulated magnetometer's true ``M = C (H - b)`` at the latest sample (uT)."""
        with self._lock:
            c = self._last_chunk
            if len(c) == 0:
                return HardSoftIron(c.soft_iron_C_true, np.asarray(self.settings.hard_iron_uT))
            return c.true_calibration(len(c) - 1)

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def inject(self, data: bytes) -> None:
        """Send raw bytes (noise, foreign sentences) into the stream."""
        with self._lock:
            self._pending += data

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.port_path + ".new"
        if os.path.islink(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.port_path)
        self._pending.clear()
        self._inbuf = b""

    def _unplug(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        if os.path.islink(self.port_path):  # ours; anything else is left alone
            os.unlink(self.port_path)

    # -- main loop -----------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                try:
                    self._step()
                except Exception:  # noqa: BLE001 (keep the fake alive; a test will notice)
                    log.exception("fake VN-100 step failed")
            self._stop.wait(_TICK_S)

    def _step(self) -> None:
        due = int((time.monotonic() - self._t0) * IMU_RATE_HZ * self.speed)
        n = due - self._k
        if n > 0:
            chunk = self._sim.generate(n)
            self._last_chunk = chunk
            k0 = self._k
            self._k = due
            if self._master is not None and not self._paused:
                self._emit(chunk, k0)
        if self._master is None:
            return
        self._read_commands()
        self._flush()

    def _flush(self) -> None:
        if not self._pending or self._master is None:
            return
        try:
            w = os.write(self._master, self._pending)
        except BlockingIOError:
            w = 0
        except OSError:
            return
        del self._pending[:w]
        if len(self._pending) > _MAX_PENDING:
            self.bytes_dropped += len(self._pending)
            self._pending.clear()

    # -- outputs -------------------------------------------------------------------------
    def _reg_int(self, reg: int, i: int = 0) -> int:
        return int(self.registers[reg][i])

    def _mag_cal(self) -> HardSoftIron:
        p = np.array([float(v) for v in self.registers[23]])
        p[9:] *= GAUSS_TO_UT
        try:
            cal = HardSoftIron.from_params(p)
        except ValueError:
            cal = HardSoftIron.identity()
        mode, out = self._reg_int(44, 0), self._reg_int(44, 1)
        if mode == 1 and out == 3:
            cal = cal.compose(self._hsi_estimate())
        return cal

    def _compensation(self, reg: int) -> tuple[np.ndarray, np.ndarray]:
        """Register 25 or 84 as ``(C, B)`` of ``C (reading - B)``."""
        p = np.array([float(v) for v in self.registers[reg]])
        return p[:9].reshape(3, 3), p[9:]

    def _hsi_estimate(self) -> HardSoftIron:
        mode = self._reg_int(44, 0)
        if mode == 1:  # "converged" at once on the truth
            c = self._last_chunk
            if len(c):
                return c.true_calibration(len(c) - 1)
            return HardSoftIron(c.soft_iron_C_true, np.asarray(self.settings.hard_iron_uT))
        return HardSoftIron.identity()

    def _emit(self, c: SimChunk, k0: int) -> None:
        ador = self._reg_int(6)
        adof = self._reg_int(7)
        bin_mode = self._reg_int(75, 0)
        bin_div = max(1, self._reg_int(75, 1))
        a_div = IMU_RATE_HZ // adof if adof in ASCII_RATES_HZ else 0
        cal = self._mag_cal() if ador in (8, 13, 14) or bin_mode else None
        self._comp = (self._compensation(25), self._compensation(84))
        out = bytearray()
        for j in range(len(c)):
            k = k0 + j
            mag = c.mag_uT[j]
            if not np.all(np.isfinite(mag)):
                if self._last_mag is None:
                    continue
                mag = self._last_mag
            self._last_mag = mag
            if ador and a_div and k % a_div == 0:
                out += self._ascii(ador, c, j, mag, cal)
            if bin_mode and k % bin_div == 0:
                out += self._binary(c, j, k, mag, cal)
        self._pending += out

    def _compensated(self, a: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The accelerometer and gyro readings with registers 25 and 84 applied."""
        (Ca, Ba), (Cg, Bg) = self._comp
        return Ca @ (a - Ba), Cg @ (g - Bg)

    def _ascii(self, ador: int, c: SimChunk, j: int, mag: np.ndarray, cal: HardSoftIron | None) -> bytes:
        g, a = c.gyro_rad_s[j], c.accel_m_s2[j]
        if ador == 19:
            return format_vnimu(mag, a, g, float(c.temp_C[j]), PRESSURE_KPA)
        a, g = self._compensated(a, g)
        m = cal.apply(mag) if cal is not None else mag
        q = c.quat_true[j]
        if ador == 14:
            return format_vnymr(quat_to_euler_deg(q), m, a, g)
        if ador == 8:
            return format_vnqmr(q, m, a, g)
        return format_vnmar(m, a, g)

    def _binary(self, c: SimChunk, j: int, k: int, mag: np.ndarray, cal: HardSoftIron | None) -> bytes:
        words = self.registers[75][2:]
        groups = int(words[0], 16)
        sel = [g for g in range(7) if groups >> g & 1]
        g_ = c.gyro_rad_s[j].tolist()
        a_ = c.accel_m_s2[j].tolist()
        ac, gc = (v.tolist() for v in self._compensated(c.accel_m_s2[j], c.gyro_rad_s[j]))
        raw = (mag / GAUSS_TO_UT).tolist()
        comp = ((cal.apply(mag) if cal is not None else mag) / GAUSS_TO_UT).tolist()
        q = c.quat_true[j]
        qv = [float(q[1]), float(q[2]), float(q[3]), float(q[0])]
        ypr = list(quat_to_euler_deg(q))
        temp = float(c.temp_C[j])
        t_ns = int(round((k - self._boot_k) * 1e9 / IMU_RATE_HZ))
        values = {
            (0, 0): (t_ns,), (1, 0): (t_ns,),
            (0, 3): ypr, (4, 1): ypr, (0, 4): qv, (4, 2): qv,
            (0, 5): gc, (2, 10): gc, (0, 8): ac, (2, 9): ac,
            (0, 9): a_ + g_, (0, 10): comp + [temp, PRESSURE_KPA],
            (2, 1): raw, (2, 2): a_, (2, 3): g_, (2, 4): (temp,), (2, 5): (PRESSURE_KPA,), (2, 8): comp,
        }  # fmt: skip
        fields: dict[tuple[int, int], object] = {}
        for gi, g in enumerate(sel):
            w = int(words[1 + gi], 16)
            for b in range(15):
                if w >> b & 1:
                    fields[(g, b)] = values.get((g, b), bytes(FIELDS[g][b][1]))
        return encode_packet(fields)

    # -- commands ------------------------------------------------------------------------
    def _read_commands(self) -> None:
        if self._master is None:
            return
        try:
            r, _, _ = select.select([self._master], [], [], 0)
            if not r:
                return
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # EIO: nobody has the slave open
        self._inbuf += data
        *lines, self._inbuf = self._inbuf.split(b"\n")
        if len(self._inbuf) > 512:
            self._inbuf = b""
            self._reply("VNERR,02")
        for line in lines:
            line = line.strip()
            if line:
                self.commands.append(line)
                if self.answer_commands:
                    self._command(line)

    def _reply(self, body: str) -> None:
        self._pending += append_checksum(body, "8")

    def _err(self, code: int) -> None:
        self._reply(f"VNERR,{code:02X}")

    def _command(self, line: bytes) -> None:
        i = line.rfind(b"$")
        line = line[i:] if i >= 0 else line
        star = line.rfind(b"*")
        if not line.startswith(b"$VN") or star < 0:
            return self._err(4)
        try:
            verify_checksum(line[1:star], line[star + 1 :])
        except ParseError:
            return self._err(3)
        f = line[1:star].decode("ascii", errors="replace").split(",")
        cmd = f[0]
        if cmd == "VNWNV":
            self.flash = {k: list(v) for k, v in self.registers.items()}
            self.saves += 1
            return self._reply("VNWNV")
        if cmd == "VNRFS":
            self.registers = {k: list(v) for k, v in self._factory.items()}
            return self._reply("VNRFS")
        if cmd == "VNRST":
            self.registers = {k: list(v) for k, v in self.flash.items()}
            self._boot_k = self._k
            return self._reply("VNRST")
        if cmd == "VNASY":
            if len(f) != 2 or f[1] not in ("0", "1"):
                return self._err(7)
            self._paused = f[1] == "0"
            return self._reply(f"VNASY,{f[1]}")
        if cmd not in ("VNRRG", "VNWRG"):
            return self._err(4)
        if len(f) < 2 or not f[1].strip().isdigit():
            return self._err(5)
        reg = int(f[1])
        if reg not in self.registers and reg != 47:
            return self._err(8)
        if cmd == "VNRRG":
            if len(f) != 2:
                return self._err(6)
            return self._reply(",".join([f"VNRRG,{reg:02d}", *self._read_reg(reg)]))
        if reg in _READ_ONLY:
            return self._err(9)
        code = self._write_reg(reg, f[2:])
        if code:
            return self._err(code)
        return self._reply(",".join([f"VNWRG,{reg:02d}", *self.registers[reg]]))

    def _read_reg(self, reg: int) -> list[str]:
        if reg == 47:
            p = self._hsi_estimate().params().astype(float)
            p[9:] /= GAUSS_TO_UT
            return [_f(x) for x in p]
        return self.registers[reg]

    def _write_reg(self, reg: int, vals: list[str]) -> int:
        """Validate and store; returns a VectorNav error code or 0."""
        want = {5: 1, 6: 1, 7: 1, 23: 12, 25: 12, 44: 3, 84: 12}.get(reg)
        if want is not None and len(vals) != want:
            return 5 if len(vals) < want else 6
        try:
            if reg == 5:
                if int(vals[0]) not in BAUD_RATES:
                    return 7
            elif reg == 6:
                if int(vals[0]) not in _ADOR_VALUES:
                    return 7
                vals = [str(int(vals[0]))]
            elif reg == 7:
                if int(vals[0]) not in ASCII_RATES_HZ:
                    return 7
                vals = [str(int(vals[0]))]
            elif reg in (23, 25, 84):
                p = [float(v) for v in vals]
                if not all(math.isfinite(x) for x in p):
                    return 7
                vals = [_f(x) for x in p]
            elif reg == 44:
                m, o, r = (int(v) for v in vals)
                if m not in (0, 1, 2) or o not in (1, 3) or not 1 <= r <= 5:
                    return 7
                vals = [str(1 if m == 2 else m), str(o), str(r)]  # reset, then run
            elif reg == 75:
                code = self._check_binary_config(vals)
                if code:
                    return code
                vals = [str(int(vals[0])), str(int(vals[1])), f"{int(vals[2], 16):02X}",
                        *[f"{int(v, 16):04X}" for v in vals[3:]]]
        except ValueError:
            return 7
        self.registers[reg] = list(vals)
        return 0

    @staticmethod
    def _check_binary_config(vals: list[str]) -> int:
        if len(vals) < 3:
            return 5
        mode, div, groups = int(vals[0]), int(vals[1]), int(vals[2], 16)
        if mode not in (0, 1, 2, 3) or div < 1 or groups & 0x80:
            return 7
        sel = [g for g in range(7) if groups >> g & 1]
        if any(g not in _VN100_GROUPS for g in sel):
            return 7
        if len(vals) != 3 + len(sel):
            return 5 if len(vals) < 3 + len(sel) else 6
        for g, w in zip(sel, vals[3:]):
            word = int(w, 16)
            if word & 0x8000 or any(word >> b & 1 and b not in FIELDS[g] for b in range(15)):
                return 7
        return 0
