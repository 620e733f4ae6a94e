"""The ROS 2 sink's per-sample path (:class:`service.ros2_msgs.RecordEncoder`, the sink's
hand-off and attachments) publishes the same bytes as the implementation before it: on
thousands of random records (random attitudes, sigmas, biases, calibrations, samples with
and without each sensor, float32 and integer arrays, identity and other mountings, host
times with jitter, batches and resets), the ``Imu`` and ``MagneticField`` bytes equal, to
the byte, ``ImuPacker.pack`` / ``MagPacker.pack`` of the record's own vectors stamped by
the previous stamp mapping (kept below as it was); the attachment equals
``ros2_graph.attachment``; through a real Zenoh session on 127.0.0.1 the payloads that
arrive are those; the bounded hand-off drops the oldest records."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import json
import struct
import time

import numpy as np
import pytest
import zenoh

from ahrs.filter import AhrsFilter
from ahrs.quat import euler_deg_to_quat
from ahrs.types import FilterSettings
from drivers.sample import Sample
from drivers.sim import SimSettings, simulate
from service.config import DeviceRos2Config, Ros2Config
from service.output import Mounting, OutputPipeline
from service import ros2_msgs
from service.ros2_graph import attachment, parse_attachment
from service.ros2_msgs import ImuPacker, MagPacker, RecordEncoder, StampMapper
from service.ros2_sink import Ros2DeviceSink, Ros2Node
from service.testing import free_port, wait_until
from tests.extensions import compiled_or_skip


class PreviousStampMapper:
    """``StampMapper.stamp`` as it was (main at 11ab266), the reference."""

    def __init__(self, drift_per_s: float = 2e-4, resync_s: float = 1.0):
        self.drift_per_s = float(drift_per_s)
        self.resync_s = float(resync_s)
        self._offset = None
        self._t_prev = None

    def stamp(self, t_s, host_unix_s):
        if host_unix_s is None:
            return float(t_s)
        t = float(t_s)
        d = float(host_unix_s) - t
        off, tp = self._offset, self._t_prev
        if off is None or tp is None or t <= tp or abs(d - off) > self.resync_s:
            off = d
        else:
            dt = t - tp
            off = max(min(off + self.drift_per_s * dt, d), off - 0.5 * dt)
        self._offset, self._t_prev = off, t
        return t + off


def previous_messages(rec, stamps, imu_packer, mag_packer, imu=True, mag=True):
    """``Ros2DeviceSink._publish`` as it was: the record's vectors through the packers."""
    stamp = stamps.stamp(rec.t_s, rec.host_unix_s)
    imu_b = mag_b = None
    if imu:
        imu_b = imu_packer.pack(stamp, rec.quat_wxyz, rec.out.attitude_sigma_deg, rec.gyro_rad_s, rec.accel_m_s2)
    if mag:
        m = rec.mag_uT
        if m is not None:
            mag_b = mag_packer.pack(stamp, m)
    return imu_b, mag_b


def same_mag(got: bytes | None, want: bytes | None, packer: MagPacker) -> bool:
    """``MagneticField`` bytes equal but for the last bits of ``M = C (H - b)``: numpy's BLAS
    (the struct path) and ``service/_cdr.c`` sum the products in their own order, so the
    field may differ by a few units in the last place (1e-13 of its size allowed here,
    against 1e-6 for a wrong unit or a swapped axis)."""
    if got is None or want is None:
        return got is want
    o = packer._off
    if len(got) != len(want) or got[:o] != want[:o] or got[o + 24:] != want[o + 24:]:
        return False
    a, b = np.array(struct.unpack_from("<3d", got, o)), np.array(struct.unpack_from("<3d", want, o))
    return bool(np.all(np.abs(a - b) <= 1e-13 * np.linalg.norm(b)))


@pytest.fixture(params=["c", "struct"])
def packing(request, monkeypatch):
    """Each test of the encoder on both packings: ``service._cdr`` (where built) and struct."""
    if request.param == "c":
        _compiled_cdr()
    else:
        monkeypatch.setattr(ros2_msgs, "_cdr", None)
    return request.param


def _compiled_cdr():
    return compiled_or_skip("service._cdr", "the struct path")


@pytest.fixture(scope="module")
def outputs():
    """Real filter outputs (every field as the filter makes it), to be varied at random."""
    ch = simulate(SimSettings(scenario="mixed", seed=4, rate_hz=100.0, mag_rate_hz=100.0), 4.0)
    f = AhrsFilter(FilterSettings())
    outs = []
    for i in range(len(ch.t_s)):
        o = f.step(float(ch.t_s[i]), ch.gyro_rad_s[i], ch.accel_m_s2[i], ch.mag_uT[i])
        if o is not None:
            outs.append(o)
    return outs


def _vec(rng, scale, n=3):
    """A random vector as a sensor may give it: float64, float32, a list, sometimes integers."""
    v = rng.normal(size=n) * scale
    k = rng.integers(8)
    if k == 0:
        return v.astype(np.float32)
    if k == 1:
        return np.round(v).astype(np.int64)  # zeros among them: -0.0 and 0 must not differ from numpy's path
    if k == 2:
        return [float(c) for c in v]
    if k == 3:
        v[rng.integers(n)] = 0.0
        v[rng.integers(n)] = -0.0
    return v


def _records(rng, outputs, n, mounting):
    pipe = OutputPipeline("imu0", mounting)
    t, host = 100.0 * rng.random(), 1.7e9 + 1e6 * rng.random()
    recs = []
    for _ in range(n):
        t += rng.choice([0.005, 0.005, 0.0025, 0.02, -3.0, 1e-9])  # steps, gaps, a reset, near duplicates
        if rng.random() < 0.7:  # a batch read at once shares a host time
            host = 1.7e9 + t + abs(rng.normal(0.002, 0.003)) + (5.0 if rng.random() < 0.01 else 0.0)
        o = outputs[rng.integers(len(outputs))]
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        cal = dataclasses.replace(o.calibration, C=np.eye(3) + 0.2 * rng.normal(size=(3, 3)),
                                  b_uT=rng.normal(size=3) * 20.0)
        sigma = None if rng.random() < 0.02 else np.abs(rng.normal(size=3)) * 5.0  # None: no orientation covariance
        o = dataclasses.replace(o, quat=q * np.sign(q[0]), attitude_sigma_deg=sigma,
                                gyro_bias_rad_s=rng.normal(size=3) * 0.01 * (rng.random() < 0.9),  # zeros too
                                calibration=cal)
        s = Sample(t_s=t, gyro_rad_s=None if rng.random() < 0.05 else _vec(rng, 2.0),
                   accel_m_s2=None if rng.random() < 0.05 else _vec(rng, 10.0),
                   mag_uT=None if rng.random() < 0.2 else _vec(rng, 40.0))
        recs.append(pipe.step(s, o, host_mono_s=t, host_unix_s=None if rng.random() < 0.02 else host))
    return recs


@pytest.mark.parametrize("mount", ["identity", "turned"])
def test_the_encoder_writes_the_bytes_of_the_packers_on_random_records(outputs, mount, packing):
    rng = np.random.default_rng(11 if mount == "identity" else 12)
    mounting = Mounting() if mount == "identity" else Mounting(euler_deg_to_quat(30.0, -10.0, 175.0))
    for frame_id, gyro_var, accel_var, mag_var in [("imu0_imu", 1e-6, 2.5e-3, 1e-14), ("", None, None, None),
                                                   ("abcdefg", 3.3e-7, None, 2e-13)]:
        recs = _records(rng, outputs, 1500, mounting)
        enc = RecordEncoder(ImuPacker(frame_id, gyro_var, accel_var), MagPacker(frame_id, mag_var))
        ref = PreviousStampMapper()
        ref_imu, ref_mag = ImuPacker(frame_id, gyro_var, accel_var), MagPacker(frame_id, mag_var)
        kinds = {"imu": 0, "mag": 0, "partial": 0}
        for i, rec in enumerate(recs):
            imu, mag = (True, True) if i % 5 else (bool(i % 2), not i % 2)  # decimated items too
            want = previous_messages(rec, ref, ref_imu, ref_mag, imu, mag)
            got = enc.encode(rec, imu, mag)
            if packing == "struct":
                assert got == want, f"record {i}: {rec!r}"
            else:  # the Imu to the bit; the MagneticField's M = C (H - b) to its last bits
                assert got[0] == want[0], f"record {i}: {rec!r}"
                assert same_mag(got[1], want[1], ref_mag), f"record {i}: {rec!r}"
            kinds["imu"] += want[0] is not None
            kinds["mag"] += want[1] is not None
            kinds["partial"] += want[0] is not None and (rec.gyro_rad_s is None or rec.accel_m_s2 is None)
        assert kinds["imu"] > 1000 and kinds["mag"] > 800 and kinds["partial"] > 50


def test_the_stamp_mapping_is_the_previous_one_to_the_bit():
    rng = np.random.default_rng(5)
    new, old = StampMapper(), PreviousStampMapper()
    t = 0.0
    for _ in range(20000):
        t += rng.choice([0.005, 0.001, 0.0, -0.5, 2.0, 1e-7])
        host = None if rng.random() < 0.01 else 1.7e9 + t + rng.normal(0.003, 0.004) + rng.choice([0.0, 0.0, 3.0])
        if rng.random() < 0.001:
            host = float("nan")
        a, b = new.stamp(t, host), old.stamp(t, host)
        assert a == b or (np.isnan(a) and np.isnan(b))


def _session(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("connect/endpoints", "[]")
    return zenoh.open(c)


def _client(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(c)


@pytest.mark.parametrize("mode", ["rmw_zenoh", "both"])
def test_the_sink_puts_the_previous_bytes_and_attachments_through_zenoh(outputs, mode, packing):
    rng = np.random.default_rng(8)
    recs = _records(rng, outputs, 400, Mounting())
    port = free_port()
    got: dict[str, list] = {"imu": [], "mag": [], "bridge": []}
    with _session(port) as pub_s, _client(port) as sub_s:
        node = Ros2Node(pub_s, Ros2Config(enabled=True, mode=mode))
        sink = Ros2DeviceSink(node, "imu0", DeviceRos2Config().resolved("imu0"), settings=FilterSettings())
        subs = [sub_s.declare_subscriber(sink.imu.key, lambda s: got["imu"].append(
                    (s.payload.to_bytes(), s.attachment.to_bytes()))),
                sub_s.declare_subscriber(sink.mag.key, lambda s: got["mag"].append(
                    (s.payload.to_bytes(), s.attachment.to_bytes()))),
                sub_s.declare_subscriber(sink.imu.bridge_key, lambda s: got["bridge"].append(s.payload.to_bytes()))]
        time.sleep(0.5)  # routes
        t0 = time.time_ns()
        for i, rec in enumerate(recs):
            sink.write(rec)
            if i == 49:  # the gyro covariance changes at the 51st record: the 50 before it are out
                assert wait_until(lambda: len(got["imu"]) == 50, 5.0)
            time.sleep(0.001)
        n_mag = sum(r.mag_uT is not None for r in recs)
        assert wait_until(lambda: len(got["imu"]) == len(recs) and len(got["mag"]) == n_mag, 5.0)
        t1 = time.time_ns()
        stats = sink.stats
        gyro_var = sink.imu_packer
        sink.close()
        node.close()
        for s in subs:
            s.undeclare()
    assert stats["errors"] == 0 and stats["dropped_oldest"] == 0
    assert stats["published"] == {"imu": len(recs), "mag": n_mag}
    # the reference: the previous path, with the gyro covariance the sink measured after 50 records
    first = ImuPacker("imu0_imu", None, FilterSettings().accel_noise_m_s2 ** 2)
    ref, mag_packer = PreviousStampMapper(), MagPacker("imu0_imu", (FilterSettings().mag_noise_uT * 1e-6) ** 2)
    want_imu, want_mag = [], []
    for i, rec in enumerate(recs):
        imu_b, mag_b = previous_messages(rec, ref, first if i < 50 else gyro_var, mag_packer)
        want_imu.append(imu_b)
        if mag_b is not None:
            want_mag.append(mag_b)
    assert [p for p, _ in got["imu"]] == want_imu
    assert len(got["mag"]) == len(want_mag)
    assert all(same_mag(p, w, mag_packer) for (p, _), w in zip(got["mag"], want_mag))
    assert got["bridge"] == (want_imu if mode == "both" else [])
    for topic, rx in ((sink.imu, got["imu"]), (sink.mag, got["mag"])):
        for k, (_, att) in enumerate(rx, 1):
            seq, ts, gid = parse_attachment(att)
            assert (seq, gid) == (k, topic.gid) and t0 <= ts <= t1
            assert att == attachment(seq, ts, gid)


def test_the_hand_off_drops_the_oldest_records_when_full(outputs):
    rng = np.random.default_rng(9)
    recs = _records(rng, outputs, 300, Mounting())
    port = free_port()
    with _session(port) as s:
        node = Ros2Node(s, Ros2Config(enabled=True))
        sink = Ros2DeviceSink(node, "imu0", DeviceRos2Config().resolved("imu0"), queue_size=100)
        sink._stop_thread(2.0)  # nobody takes: the queue fills
        for rec in recs:
            sink.write(rec)
        assert sink.backlog == 100 and sink.stats["dropped_oldest"] == 200
        left = []
        while sink.backlog:
            item = sink._q.get_nowait()
            if isinstance(item, tuple):
                left.append(item[0])
        assert left == recs[200:]  # the newest kept, in order
        sink.close()
        node.close()
    with pytest.raises(ValueError):
        Ros2DeviceSink(None, "imu0", DeviceRos2Config().resolved("imu0"), queue_size=0)


def test_the_compiled_packer_is_in_use_unless_the_references_are_asked_for():
    cdr = _compiled_cdr()
    want = None if os.environ.get("AHRS_KERNEL", "").strip().lower() == "python" else cdr
    assert ros2_msgs._cdr is want
    code = "from service import ros2_msgs; print(ros2_msgs._cdr is None)"
    for env_value, none in (("python", "True"), ("", "False")):
        out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "AHRS_KERNEL": env_value},
                             capture_output=True, text=True, check=True)
        assert out.stdout.strip() == none


def test_the_compiled_packer_refuses_what_it_cannot_pack():
    cdr = _compiled_cdr()
    p, m = ImuPacker("imu0_imu", 1e-6, 2.5e-3), MagPacker("imu0_imu", 1e-14)
    q, v = np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.1, -0.2, 0.3])
    good = cdr.imu(p._template, p._qoff, 5, 7, q, v, v, v, v)
    assert good == p._pack_full(5, 7, 1.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3)
    assert cdr.mag(m._template, m._off, 5, 7, np.eye(3), v, np.zeros(3)) == m._pack_full(5, 7, v)
    for bad in (v.astype(np.float32), [0.1, -0.2, 0.3], np.zeros(4), np.zeros((3, 3))[:, 0], None):
        with pytest.raises(TypeError):
            cdr.imu(p._template, p._qoff, 5, 7, q, v, bad, v, v)
        with pytest.raises(TypeError):
            cdr.mag(m._template, m._off, 5, 7, np.eye(3), bad, v)
    with pytest.raises(ValueError):
        cdr.imu(p._template[:-1], p._qoff, 5, 7, q, v, v, v, v)  # the message cut short
    with pytest.raises(ValueError):
        cdr.mag(m._template, 4, 5, 7, np.eye(3), v, v)  # a field over the stamp
    with pytest.raises(ValueError):
        cdr.imu(bytearray(p._template), p._qoff, 5, 7, q, v, v, v, v)  # bytes only
    for sec, nsec in ((2 ** 31, 0), (-2 ** 31 - 1, 0), (0, 2 ** 32), (0, -1)):
        with pytest.raises(OverflowError):
            cdr.imu(p._template, p._qoff, sec, nsec, q, v, v, v, v)
    with pytest.raises(TypeError):
        cdr.mag(m._template, m._off, 5, 7, np.eye(3), v)  # an argument short
