"""Fuzzing the input boundaries: mutated inputs into every parser and loader.

For each target, ``--n`` inputs (default 1,000,000) made by mutating valid seeds (bit
flips, byte insertions and deletions, truncation, duplication, random splices, and
numbers swapped for hostile ones: 1e308, inf, nan, -0, 1e-400, 400-digit integers). A
target passes when nothing but its documented error type is ever raised (a numpy
RuntimeWarning, e.g. an overflow on the way, counts as a failure), and every
sample it does return is finite and within the drivers' sanity limits. A second check
per stream parser feeds valid records mixed with junk and counts the valid ones kept
(each junk chunk ends with a line end or sits before a '$'/sync byte, as on a real line;
junk that makes a valid record look like part of it is not counted against the parser).

Targets and their documented errors:
    vn100-ascii   drivers.vn100_ascii.parse_sentence          ParseError (every other input re-checksummed)
    vn100-binary  drivers.vn100_binary.BinaryDecoder.feed     (none: drops are counted)
    csv           drivers.csv_serial.CsvLineParser.parse      ParseError
    replay        drivers.recording.RecordingReader           RecordingError
    config        service.config.loads_config                 ConfigError
    calibration   calib.persistence.loads_calibration         CalibrationFileError

Run:  python tests/bench/bench_fuzz.py [--n 1000000] [--targets vn100-ascii,...] [--seed 1]
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import random
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

import numpy as np  # noqa: E402

from metrics import header  # noqa: E402

_HOSTILE = [b"1e308", b"-1e308", b"inf", b"-inf", b"nan", b"NaN", b"-0", b"1e-400", b"9" * 400, b"0x10", b"1_0",
            b"", b" ", b"+", b"-", b".", b"e5", b"1e", b"\xff", b"\x00", b"\xe2\x80\xa8", b'"', b"'", b",", b"*"]


def mutate(seed: bytes, rng: random.Random) -> bytes:
    """One to four random mutations of ``seed``."""
    b = bytearray(seed)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(8)
        n = len(b)
        if op == 0 and n:  # bit flip
            i = rng.randrange(n)
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1:  # insert random bytes
            i = rng.randint(0, n)
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 2 and n:  # delete a run
            i = rng.randrange(n)
            del b[i:i + rng.randint(1, 8)]
        elif op == 3 and n:  # truncate
            del b[rng.randrange(n):]
        elif op == 4 and n:  # duplicate a run
            i = rng.randrange(n)
            j = min(n, i + rng.randint(1, 32))
            b[j:j] = b[i:j]
        elif op == 5:  # a hostile token in place of a number-like run
            digits = [i for i, c in enumerate(b) if chr(c) in "0123456789.+-eE"]
            if digits:
                i = rng.choice(digits)
                j = i
                while j < n and chr(b[j]) in "0123456789.+-eE":
                    j += 1
                while i > 0 and chr(b[i - 1]) in "0123456789.+-eE":
                    i -= 1
                b[i:j] = rng.choice(_HOSTILE)
        elif op == 6 and n:  # set a byte to a special value
            b[rng.randrange(n)] = rng.choice(b"\x00\n\r,$*\xfa\"'[]={}#\\")
        else:  # splice in a piece of another valid seed (here: itself, shifted)
            i = rng.randint(0, n)
            b[i:i] = seed[rng.randrange(max(1, len(seed))):][:rng.randint(1, 40)]
    return bytes(b)


def _sample_ok(s, limits) -> bool:
    for v, lim in ((s.gyro_rad_s, limits.max_gyro_rad_s), (s.accel_m_s2, limits.max_accel_m_s2),
                   (s.mag_uT, limits.max_mag_uT)):
        if v is not None and (not np.all(np.isfinite(v)) or float(np.linalg.norm(v)) > lim):
            return False
    return s.temp_C is None or math.isfinite(s.temp_C)


# -- targets: each returns (run one input -> None or raises, documented exception types, seeds)
def _vn_ascii():
    from drivers.vn100_ascii import ParseError, format_vnimu, format_vnmar, format_vnqmr, format_vnymr, parse_sentence
    from drivers.base import DEFAULT_LIMITS
    from drivers.sample import Sample

    seeds = [format_vnimu([20, -5, 40], [0.1, 0.2, -9.8], [0.01, -0.02, 0.03], 25.0, 101.3),
             format_vnymr([10, 5, -3], [20, -5, 40], [0.1, 0.2, -9.8], [0.01, -0.02, 0.03]),
             format_vnqmr([0.9, 0.1, 0.2, 0.3], [20, -5, 40], [0.1, 0.2, -9.8], [0.01, -0.02, 0.03]),
             format_vnmar([20, -5, 40], [0.1, 0.2, -9.8], [0.01, -0.02, 0.03]),
             format_vnimu([20, -5, 40], [0.1, 0.2, -9.8], [0.01, -0.02, 0.03], 25.0, 101.3, checksum="16"),
             b"$VNRRG,06,19*XX\r\n", b"$VNERR,03*72\r\n"]

    from drivers.checksum import append_checksum

    flip = [False]

    def run(data: bytes):
        # every other input gets a valid checksum again, so mutations reach the fields
        flip[0] = not flip[0]
        star = data.rfind(b"*")
        if flip[0] and data.startswith(b"$") and star > 0:
            try:
                data = append_checksum(data[1:star].decode("ascii"))
            except UnicodeDecodeError:
                pass
        r = parse_sentence(data)
        if isinstance(r, Sample) and not _sample_ok(r, DEFAULT_LIMITS):
            raise AssertionError(f"insane sample accepted: {r}")

    return run, (ParseError,), seeds


def _vn_binary():
    from drivers.base import DEFAULT_LIMITS
    from drivers.vn100_binary import BinaryDecoder, encode_packet, field_key

    def pkt(t_ns):
        return encode_packet({field_key("common", "TimeStartup"): (t_ns,), field_key("imu", "UncompMag"): (0.2, 0.01, 0.45),
                              field_key("imu", "UncompAccel"): (0.1, 0.2, -9.8),
                              field_key("imu", "UncompGyro"): (0.01, 0.02, 0.03), field_key("imu", "Temp"): (25.5,),
                              field_key("imu", "Pres"): (101.3,)})

    seeds = [pkt(1), pkt(1) + pkt(2), pkt(3) + b"$VNRRG,06,19*XX\r\n" + pkt(4)]

    def run(data: bytes):
        d = BinaryDecoder(on_text=lambda line: None)
        for s in d.feed(data, 0.0):
            if not _sample_ok(s, DEFAULT_LIMITS):
                raise AssertionError(f"insane sample accepted: {s}")

    return run, (), seeds


def _csv():
    from drivers.base import DEFAULT_LIMITS
    from drivers.csv_serial import CsvLineParser
    from drivers.vn100_ascii import ParseError

    p = CsvLineParser(("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "temp"))
    seeds = [b"0.01,0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0", b"0.02,0.01,0.02,0.03,0.1,0.2,-9.8,,,,25.0",
             b"t,gx,gy,gz,ax,ay,az,mx,my,mz,temp", b"0.03,0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25.0*3F"]

    def run(data: bytes):
        s = p.parse(data, 0.0)
        if s is not None and not _sample_ok(s, DEFAULT_LIMITS):
            raise AssertionError(f"insane sample accepted: {s}")

    return run, (ParseError,), seeds


def _replay():
    from drivers.base import DEFAULT_LIMITS
    from drivers.recording import RecordingError, RecordingReader

    body = "".join(f"{0.01 * i:.2f},0.01,0.02,0.03,0.1,0.2,-9.8,20,-5,40,25\n" for i in range(6))
    seeds = [("t,gx,gy,gz,ax,ay,az,mx,my,mz,temp\n" + body).encode(),
             ("t,gx,gy,gz,ax,ay,az\n0,0.01,0,0,0,0,-9.8\n0.01,,,,0,0,-9.8\n").encode()]

    def run(data: bytes):
        for s in RecordingReader(io.BytesIO(data), name="fuzz", limits=DEFAULT_LIMITS):
            if not _sample_ok(s, DEFAULT_LIMITS) or not math.isfinite(s.t_s):
                raise AssertionError(f"insane sample accepted: {s}")

    return run, (RecordingError,), seeds


def _config():
    from service.config import ConfigError, loads_config

    seeds = [b'[[devices]]\nname = "front"\nurl = "sim://?rate=100"\nattitude_rate_hz = 50\n'
             b'[devices.filter]\nmag_noise_uT = 5.0\naccel_lp_order = 2\n[devices.mounting]\nyaw_deg = 90\n'
             b'[devices.location]\nlat_deg = 48.1\nlon_deg = 11.6\ndate = 2026-12-16\n'
             b'[zenoh]\nlisten = ["tcp/127.0.0.1:7447"]\n',
             b'log_level = "info"\n[[devices]]\nurl = "vn100:///dev/ttyUSB0?baud=115200&rate=200"\n'
             b'[rerun]\nspec = "file:/tmp/x.rrd"\n']

    def run(data: bytes):
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            return  # load_config reads the file as UTF-8 and reports this itself
        loads_config(text, source="fuzz", env={})

    return run, (ConfigError,), seeds


def _calibration():
    from calib.model import HardSoftIron
    from calib.persistence import CalibrationFileError, CalibrationRecord, loads_calibration, record_to_dict

    rec = CalibrationRecord(HardSoftIron(np.array([[1.01, 0.02, 0.0], [0.02, 0.98, 0.01], [0.0, 0.01, 1.0]]),
                                         np.array([12.5, -3.25, 7.0])), field_uT=48.5, source="online")
    seeds = [json.dumps(record_to_dict(rec), indent=2).encode(), json.dumps(record_to_dict(rec)).encode()]
    # schema 3: gyro and accelerometer models with temperature models, the magnetometer's too
    from calib.linear import LinearSensorModel
    from calib.sensor_model import ImuCalibration, MagModel, SensorModel
    from calib.temperature import TemperatureModel

    def cubic(p0, slope):
        c = np.zeros((12, 4))
        c[:, 0] = p0
        c[9:12, 1:] = slope
        return TemperatureModel(c, range_C=(5.0, 45.0))

    lin = LinearSensorModel(np.array([[1, 0.01, 0], [0.002, 1, -0.003], [0, 0.004, 1]]), [1.01, 0.99, 1.0],
                            [0.01, -0.02, 0.03])
    imu = ImuCalibration(gyro=SensorModel(cubic(lin.params(), [1e-5, 1e-7, -1e-9])),
                         accel=SensorModel(cubic(lin.params(), [1e-3, 2e-5, 1e-7])),
                         mag=MagModel(cubic(rec.calibration.params(), [0.3, 0.002, -1e-5])))
    rec3 = CalibrationRecord.from_models(imu, field_uT=48.5, source="fit-temperature")
    seeds.append(json.dumps(record_to_dict(rec3), indent=1).encode())

    def run(data: bytes):
        loads_calibration(data, "fuzz")

    return run, (CalibrationFileError,), seeds


TARGETS = {"vn100-ascii": _vn_ascii, "vn100-binary": _vn_binary, "csv": _csv, "replay": _replay,
           "config": _config, "calibration": _calibration}


def mixed_stream_check(rng: random.Random, n_records: int = 20000) -> list[str]:
    """Valid records mixed with junk through the stream parsers: every valid one kept."""
    from drivers import open_device
    from drivers.vn100_ascii import format_vnimu
    from drivers.vn100_binary import BinaryDecoder, encode_packet, field_key

    lines = []
    good = format_vnimu([20, -5, 40], [0.1, 0.2, -9.8], [0.01, -0.02, 0.03], 25.0, 101.3)
    parts = []
    for _ in range(n_records):
        if rng.random() < 0.5:
            junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 300)))
            parts.append(junk + (b"\n" if rng.random() < 0.5 else b""))  # with or without a line end
        parts.append(good)
    dev = open_device("vn100:loop://")
    try:
        stream = b"".join(parts)
        got = []
        for i in range(0, len(stream), 4096):
            dev.send(stream[i:i + 4096])
            got += dev.read(0.0)
        end = time.monotonic() + 10.0
        while len(got) < n_records and time.monotonic() < end:
            got += dev.read(0.05)
        internal = dev.stats["internal_errors"]
    finally:
        dev.close()
    lines.append(f"| vn100-ascii stream (loop://) | {n_records} sentences, junk before half of them | "
                 f"{len(got)} kept ({100.0 * len(got) / n_records:.2f} %), internal errors {internal} |")

    def pkt(t_ns):
        return encode_packet({field_key("common", "TimeStartup"): (t_ns,), field_key("imu", "UncompMag"): (0.2, 0.01, 0.45),
                              field_key("imu", "UncompAccel"): (0.1, 0.2, -9.8),
                              field_key("imu", "UncompGyro"): (0.01, 0.02, 0.03)})

    parts = []
    for k in range(n_records):
        if rng.random() < 0.5:
            parts.append(bytes(rng.choice([b for b in range(256) if b != 0xFA]) for _ in range(rng.randint(1, 300))))
        parts.append(pkt(k + 1))
    d = BinaryDecoder(on_text=lambda line: None)
    stream = b"".join(parts)
    out = []
    for i in range(0, len(stream), 4096):
        out += d.feed(stream[i:i + 4096], 0.0)
    kept = len({round(s.t_s * 1e9) for s in out})
    lines.append(f"| vn100-binary stream | {n_records} packets, junk (no sync byte) before half of them | "
                 f"{kept} kept ({100.0 * kept / n_records:.2f} %) |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="mutated inputs per target")
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    import logging

    logging.disable(logging.CRITICAL)  # the drop logs of a million bad inputs
    import warnings

    warnings.simplefilter("error", RuntimeWarning)  # an overflow on the way counts as a failure too
    rng = random.Random(args.seed)
    print(header(f"Fuzz: {args.n:,} mutated inputs per target"))
    print("| target | inputs | accepted | documented errors | other exceptions | s |")
    print("|---|---|---|---|---|---|")
    failed = False
    for name in args.targets.split(","):
        run, allowed, seeds = TARGETS[name]()
        ok = errors = 0
        others: dict[str, int] = {}
        example: dict[str, bytes] = {}
        t0 = time.perf_counter()
        for _ in range(args.n):
            data = mutate(rng.choice(seeds), rng)
            try:
                run(data)
                ok += 1
            except allowed:
                errors += 1
            except Exception as e:  # noqa: BLE001 - what the fuzz looks for
                k = f"{type(e).__name__}: {str(e)[:80]}"
                others[k] = others.get(k, 0) + 1
                example.setdefault(k, data)
        dt = time.perf_counter() - t0
        print(f"| {name} | {args.n:,} | {ok:,} | {errors:,} | {sum(others.values()):,} | {dt:.0f} |", flush=True)
        for k, c in sorted(others.items(), key=lambda kv: -kv[1])[:5]:
            failed = True
            print(f"|   {k} | {c} | example {example[k][:120]!r} | | | |")
    print()
    print("| stream check | input | result |")
    print("|---|---|---|")
    for line in mixed_stream_check(rng, n_records=min(20000, max(1000, args.n // 50))):
        print(line)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
