"""One output pipeline (:mod:`service.output`): the mounting, the compensated field and the
change events computed once, and every sink shown the same record.

The end-to-end test runs the real daemon on a recording with a 90 deg yaw mounting, a real
Zenoh session on 127.0.0.1 (multicast scouting off) subscribed to its attitude, and a real
``.rrd`` read back with ``rerun.chunk.RrdReader``; ``ahrs-replay --config`` runs the same
recording with the same device: the three attitudes agree.
"""

from __future__ import annotations

import csv
import json
import math
import threading
import time

import numpy as np
import pytest

from ahrs.quat import euler_deg_to_quat, quat_mul, quat_to_euler_deg, rotate
from ahrs.types import AhrsOutput, CalibrationEstimate, CalStatus
from drivers.sample import Sample
from service import record_cli, replay_cli
from service.config import load_config
from service.csv_sink import OUTPUT_COLUMNS, ReplayCsvWriter
from service.daemon import ExitCode, run
from service.output import EventKind, Mounting, OutputPipeline, Sink
from service.payloads import attitude_dict
from service.rerun_sink import RerunSink
from service.testing import client_session, daemon_config_text, free_port, query_json, read_rrd
from service.zenoh_io import DeviceChannel

C_CAL = np.array([[1.1, 0.02, 0.0], [0.02, 0.9, 0.01], [0.0, 0.01, 1.05]])
B_CAL = np.array([10.0, -5.0, 3.0])


def _output(q, t=1.0, status=CalStatus.COARSE, learning="learning", mag_disturbed=False, accel_disturbed=False,
            declination=None) -> AhrsOutput:
    yaw, pitch, roll = quat_to_euler_deg(q)
    cal = CalibrationEstimate(C=C_CAL, b_uT=B_CAL, b_sigma_uT=np.full(3, 0.5), C_sigma=np.full((3, 3), 0.01),
                              status=status, learning=learning, field_uT=50.0, dip_deg=60.0, coverage=0.5,
                              residual_pct=1.5)
    return AhrsOutput(t_s=t, quat=np.asarray(q, dtype=float), yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll,
                      heading_mag_deg=(yaw - (declination or 0.0)) % 360.0,
                      heading_true_deg=None if declination is None else yaw % 360.0, declination_deg=declination,
                      attitude_sigma_deg=np.array([0.4, 0.5, 2.0]), gyro_bias_rad_s=np.array([0.01, -0.02, 0.003]),
                      calibration=cal, mag_disturbed=mag_disturbed, accel_disturbed=accel_disturbed, mag_used=True,
                      accel_used=True, mag_nis=1.0, accel_nis=1.0, mag_innovation_uT=np.zeros(3),
                      accel_innovation_m_s2=np.zeros(3), at_rest=False)


def _sample(t=1.0) -> Sample:
    return Sample(t_s=t, gyro_rad_s=np.array([0.11, -0.02, 0.303]), accel_m_s2=np.array([0.5, -0.2, -9.8]),
                  mag_uT=np.array([30.0, 5.0, 40.0]), temp_C=21.0)


# -- the record ------------------------------------------------------------------------------
def test_mounting_applied_once_to_attitude_and_vectors():
    q_bs = euler_deg_to_quat(90.0, 0.0, 0.0)  # the sensor is turned 90 deg right in the body
    q_ws = euler_deg_to_quat(120.0, 10.0, -5.0)
    out = _output(q_ws, declination=3.0)
    s = _sample()
    rec = OutputPipeline("imu0", Mounting(q_bs)).step(s, out, 5.0, 6.0)
    assert rec.initialised and rec.device == "imu0" and (rec.host_mono_s, rec.host_unix_s) == (5.0, 6.0)
    # q_wb = q_ws conj(q_bs): a sensor vector and its body image map to the same world vector
    v_s = np.array([0.3, -0.5, 0.8])
    np.testing.assert_allclose(rotate(rec.quat_wxyz, rotate(q_bs, v_s)), rotate(q_ws, v_s), atol=1e-12)
    np.testing.assert_allclose(quat_mul(rec.quat_wxyz, q_bs), q_ws, atol=1e-12)
    assert (rec.yaw_deg, rec.pitch_deg, rec.roll_deg) == pytest.approx(quat_to_euler_deg(rec.quat_wxyz))
    assert rec.heading_true_deg == pytest.approx(rec.yaw_deg % 360.0)
    assert rec.heading_mag_deg == pytest.approx((rec.yaw_deg - 3.0) % 360.0)
    R_bs = Mounting(q_bs).R_bs
    np.testing.assert_allclose(rec.gyro_bias_rad_s, R_bs @ out.gyro_bias_rad_s, atol=1e-15)
    np.testing.assert_allclose(rec.gyro_rad_s, R_bs @ (s.gyro_rad_s - out.gyro_bias_rad_s), atol=1e-15)
    np.testing.assert_allclose(rec.accel_m_s2, R_bs @ s.accel_m_s2, atol=1e-15)
    # the compensated field once: sensor frame for the calibration views, body frame for the rest
    M = C_CAL @ (s.mag_uT - B_CAL)
    np.testing.assert_allclose(rec.mag_sensor_uT, M, atol=1e-12)
    np.testing.assert_allclose(rec.mag_uT, R_bs @ M, atol=1e-12)
    # the sigma is about world axes: a body-side rotation leaves it as it is
    d = attitude_dict(rec, 0)
    assert d["sigma_deg"] == [0.4, 0.5, 2.0] and d["quat_wxyz"] == [float(c) for c in rec.quat_wxyz]


def test_identity_mounting_passes_the_filter_values_through():
    out = _output(euler_deg_to_quat(-100.0, 3.0, 4.0))
    rec = OutputPipeline("imu0").step(_sample(), out)
    assert rec.quat_wxyz.tolist() == out.quat.tolist()
    assert (rec.yaw_deg, rec.pitch_deg, rec.roll_deg, rec.heading_mag_deg) == (
        out.yaw_deg, out.pitch_deg, out.roll_deg, out.heading_mag_deg)
    assert rec.heading_true_deg is None and rec.host_mono_s is None


def test_before_initialisation_the_raw_sample_rotated():
    q_bs = euler_deg_to_quat(0.0, 0.0, 180.0)
    s = _sample()
    rec = OutputPipeline("imu0", Mounting(q_bs)).step(s, None)
    assert not rec.initialised and rec.quat_wxyz is None and rec.yaw_deg is None and rec.events == ()
    assert rec.mag_sensor_uT is None
    np.testing.assert_allclose(rec.mag_uT, [30.0, -5.0, -40.0], atol=1e-12)  # raw, roll 180: y, z flipped
    np.testing.assert_allclose(rec.gyro_rad_s, [0.11, 0.02, -0.303], atol=1e-12)
    with pytest.raises(ValueError, match="initialised"):
        attitude_dict(rec, 0)
    assert OutputPipeline("imu0").step(Sample(t_s=0.0), None).mag_uT is None


def test_change_events_once_at_the_step_they_happen():
    pipe = OutputPipeline("imu0")
    q = euler_deg_to_quat(10.0, 0.0, 0.0)
    steps = [
        dict(),  # first output: calibration none -> COARSE
        dict(),
        dict(mag_disturbed=True),
        dict(mag_disturbed=True, accel_disturbed=True),
        dict(accel_disturbed=True),
        dict(status=CalStatus.GOOD),
        dict(status=CalStatus.GOOD),
        dict(status=CalStatus.GOOD, learning="frozen"),
    ]
    got = []
    for k, kw in enumerate(steps):
        rec = pipe.step(_sample(t=0.1 * k), _output(q, t=0.1 * k, **kw))
        got.append([(ev.kind, ev.warning) for ev in rec.events])
        for ev in rec.events:
            assert ev.t_s == pytest.approx(0.1 * k)
    assert got == [
        [(EventKind.CALIBRATION, False)],
        [],
        [(EventKind.MAG_DISTURBANCE_START, True)],
        [(EventKind.ACCEL_DISTURBANCE_START, True)],
        [(EventKind.MAG_DISTURBANCE_END, False)],
        [(EventKind.CALIBRATION, False), (EventKind.ACCEL_DISTURBANCE_END, False)],
        [],
        [(EventKind.CALIBRATION, False)],
    ]
    # the message is the one every sink shows
    rec = OutputPipeline("x").step(_sample(), _output(q))
    assert rec.events[0].message == "calibration none -> COARSE (learning); coverage 0.50, residual 1.5 %"
    assert rec.events[0].status_before is None and rec.events[0].status is CalStatus.COARSE


def test_replay_writer_formats_the_record():
    import io

    buf = io.StringIO()
    w = ReplayCsvWriter(buf)
    pipe = OutputPipeline("r", Mounting(euler_deg_to_quat(90.0, 0.0, 0.0)))
    w.write(pipe.step(_sample(0.0), None))
    w.write(pipe.step(_sample(0.01), _output(euler_deg_to_quat(120.0, 0.0, 0.0), t=0.01)))
    w.close()
    rows = list(csv.reader(io.StringIO(buf.getvalue())))
    assert tuple(rows[0]) == OUTPUT_COLUMNS and rows[1] == ["0"] + [""] * (len(OUTPUT_COLUMNS) - 1)
    assert float(rows[2][OUTPUT_COLUMNS.index("yaw_deg")]) == pytest.approx(30.0)
    assert float(rows[2][OUTPUT_COLUMNS.index("heading_deg")]) == pytest.approx(30.0)
    assert w.rows == 2



def test_replay_writer_rows_are_csv_writer_rows_of_the_nine_digit_cells():
    """The writer formats a row in one %-format; the text is csv.writer's of each cell
    formatted with 9 significant digits, for attitudes, sigmas and times of every size
    (NaN, infinities, -0 and subnormals included) and for rows before initialisation."""
    import io
    import random

    def fmt(v):
        return f"{v:.9g}"

    rng = random.Random(13)
    special = [float("nan"), float("inf"), -float("inf"), -0.0, 5e-324, 1e-5, 123456789.5, 1e300]
    buf, ref = io.StringIO(), io.StringIO()
    w, ref_w = ReplayCsvWriter(buf), csv.writer(ref, lineterminator="\n")
    ref_w.writerow(OUTPUT_COLUMNS)
    pipe = OutputPipeline("r")
    for k in range(300):
        t = rng.choice(special) if k % 50 == 7 else rng.uniform(0, 1e5)
        if k % 9 == 0:
            rec = pipe.step(_sample(t), None)
            ref_w.writerow([fmt(t)] + [""] * (len(OUTPUT_COLUMNS) - 1))
        else:
            out = _output(euler_deg_to_quat(rng.uniform(-180, 180), rng.uniform(-89, 89), rng.uniform(-180, 180)),
                          t=t, status=rng.choice(list(CalStatus)), mag_disturbed=rng.random() < 0.3,
                          declination=rng.choice([None, 3.5]))
            sig = np.array([rng.choice(special) if k % 13 == 0 else rng.uniform(0, 10) ** rng.randint(-3, 3)
                            for _ in range(3)])
            object.__setattr__(out, "attitude_sigma_deg", sig)
            rec = pipe.step(_sample(t), out)
            heading = rec.heading_true_deg if rec.heading_true_deg is not None else rec.heading_mag_deg
            q = rec.quat_wxyz
            ref_w.writerow([fmt(t), fmt(q[0]), fmt(q[1]), fmt(q[2]), fmt(q[3]), fmt(rec.yaw_deg), fmt(rec.pitch_deg),
                            fmt(rec.roll_deg), fmt(heading), int(out.calibration.status), int(out.mag_disturbed),
                            fmt(sig[0]), fmt(sig[1]), fmt(sig[2])])
        w.write(rec)
    w.close()
    assert buf.getvalue() == ref.getvalue()
    assert w.rows == 300

def test_the_three_sinks_implement_the_protocol(tmp_path):
    import io

    import zenoh

    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    sess = zenoh.open(conf)
    try:
        ch = DeviceChannel(sess, "imu0", "ahrs/imu0", binary=False, queue_size=8, publish_imu=False,
                           status_fn=dict, calibration_fn=dict, config_fn=dict, command_fn=lambda *a: None)
        rr_sink = RerunSink(f"save:{tmp_path / 'p.rrd'}")
        for sink in (ch, rr_sink, ReplayCsvWriter(io.StringIO())):
            assert isinstance(sink, Sink), type(sink).__name__
        ch.close()
        rr_sink.close()
    finally:
        sess.close()



def test_a_batch_written_at_once_publishes_what_record_by_record_writes_publish():
    """DeviceChannel.write_many (the daemon's one call per read batch) and write (one call
    per record) put the same messages on Zenoh, in the same order, with the same payloads:
    attitude decimated to 50 Hz on sample time (over a gap and a time reset) and imu for
    every record, received by a real subscriber on 127.0.0.1."""
    import random

    import zenoh

    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    sess = zenoh.open(conf)
    got: dict[str, list] = {"one": [], "many": []}
    lock = threading.Lock()

    def on_sample(s):
        prefix, kind = str(s.key_expr).split("/")[1:3]
        with lock:
            got[prefix].append((kind, s.payload.to_bytes()))

    times = [0.005 * k for k in range(400)] + [2.0 + 0.005 * k for k in range(500, 700)] + \
            [0.005 * k for k in range(200)]  # a gap, then the time starts again
    pipe = OutputPipeline("imu0")
    recs = [pipe.step(_sample(t), None if k < 5 else _output(euler_deg_to_quat(k * 0.7, 0.0, 0.0), t=t), 1.0 + t,
                      2.0 + t) for k, t in enumerate(times)]
    client = client_session(port)
    try:
        sub = client.declare_subscriber("ahrs/**", on_sample)
        chans = {name: DeviceChannel(sess, "imu0", f"ahrs/{name}", binary=False, queue_size=4096, publish_imu=True,
                                     status_fn=dict, calibration_fn=dict, config_fn=dict, command_fn=lambda *a: None,
                                     attitude_rate_hz=50.0) for name in ("one", "many")}
        time.sleep(0.5)  # the subscriber known to the publishers
        rng = random.Random(13)
        for name in ("one", "many"):  # one channel after the other, paced: nothing dropped on the way
            k = 0
            while k < len(recs):
                n = rng.randint(1, 9)
                if name == "one":
                    for r in recs[k:k + n]:
                        chans[name].write(r)
                else:
                    chans[name].write_many(recs[k:k + n])
                k += n
                time.sleep(0.002)
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                with lock:
                    if len(got[name]) >= len(got["one"]) > len(recs):
                        break
                time.sleep(0.05)
        time.sleep(0.3)
        for ch in chans.values():
            ch.close()
        sub.undeclare()
    finally:
        client.close()
        sess.close()
    with lock:
        one, many = list(got["one"]), list(got["many"])
    for kind in ("attitude", "imu"):  # (each key's messages in order; the two keys interleave freely)
        a, b = [p for k, p in one if k == kind], [p for k, p in many if k == kind]
        assert a == b, kind
    n_att = sum(1 for kind, _ in one if kind == "attitude")
    assert sum(1 for kind, _ in one if kind == "imu") == len(recs)
    assert 100 < n_att < len(recs) // 3  # decimated: 50 Hz of 200 Hz records, after the first five

# -- end to end: the same body attitude in Zenoh, Rerun and ahrs-replay ------------------------
def _rrd_rows(path) -> dict[str, list[tuple[float, dict]]]:
    return read_rrd(path)[0]


def _key(t: float) -> int:
    return int(round(t * 1e4))  # samples are 10 ms apart


def _replay_rows(path) -> dict[int, dict[str, str]]:
    with open(path, newline="") as f:
        return {_key(float(r["t"])): r for r in csv.DictReader(f) if r["qw"]}


def _run_daemon(cfg_path, port: int, key_expr: str) -> list[tuple[str, dict]]:
    """Run ``ahrsd`` on the config until its source ends; (key, JSON) of every publication
    under ``key_expr``, in arrival order. The device opens once our subscriber is known to
    the daemon, so nothing is missed."""
    from drivers import open_device

    go = threading.Event()
    got: list[tuple[str, dict]] = []
    lock = threading.Lock()
    sessions = []

    def opener(url):
        go.wait(10.0)
        return open_device(url)

    def on_sample(s):
        with lock:
            got.append((str(s.key_expr), json.loads(s.payload.to_bytes())))

    def ready(_daemon):
        sess = client_session(port)
        sessions.append((sess, sess.declare_subscriber(key_expr, on_sample)))
        assert query_json(sess, "ahrs/imu0/status"), "the daemon did not answer"
        time.sleep(0.3)
        go.set()

    try:
        assert run(load_config(cfg_path), opener=opener, daemon_ready=ready) == ExitCode.OK
    finally:
        for sess, sub in sessions:
            sub.undeclare()
            sess.close()
    with lock:
        return list(got)


def test_mounted_attitude_is_the_same_in_rerun_zenoh_and_ahrs_replay(tmp_path):
    rec_csv = tmp_path / "rec.csv"
    assert record_cli.main(["sim://?rate=100&seed=5&scenario=tumble&realtime=0&duration=8", "-o", str(rec_csv)]) == 0
    port = free_port()
    rrd = tmp_path / "ahrsd.rrd"
    text = daemon_config_text(port, str(tmp_path / "state"), [
        {"name": "imu0", "url": f"file://{rec_csv}?realtime=1&speed=4", "mounting": {"yaw_deg": 90.0}}],
        extra=f'\n[rerun]\nspec = "save:{rrd}"\n')
    cfg_path = tmp_path / "ahrs.toml"
    cfg_path.write_text(text)

    # ahrs-replay first (the daemon saves a calibration file at its stop, which the replay
    # would then start from): with the device's mounting, and without (the sensor's attitude)
    body_csv, sensor_csv = tmp_path / "body.csv", tmp_path / "sensor.csv"
    assert replay_cli.main([str(rec_csv), "-o", str(body_csv), "--config", str(cfg_path)]) == 0
    assert replay_cli.main([str(rec_csv), "-o", str(sensor_csv)]) == 0

    got = [d for key, d in _run_daemon(cfg_path, port, "ahrs/imu0/attitude") if key == "ahrs/imu0/attitude"]
    zen = {_key(d["t_s"]): d for d in got}
    body = _replay_rows(body_csv)
    sensor = _replay_rows(sensor_csv)
    rows = _rrd_rows(rrd)
    rr_body = rows["/imu0/world/body"]
    rr_euler = {_key(t): c["Scalars:scalars"] for t, c in rows["/imu0/series/attitude/euler_deg"]}
    assert len(zen) >= 0.9 * len(body) and len(body) > 700, (len(zen), len(body))
    assert len(rr_body) > 200

    compared = 0
    for t, comps in rr_body:
        k = _key(t)
        if k not in zen:
            continue
        x, y, z, w = comps["Transform3D:quaternion"][0]  # rerun: xyzw (float32)
        q_zen = np.array(zen[k]["quat_wxyz"])
        np.testing.assert_allclose([w, x, y, z], q_zen, atol=2e-6, err_msg=f"t={t}")
        np.testing.assert_allclose(rr_euler[k], [zen[k]["yaw_deg"], zen[k]["pitch_deg"], zen[k]["roll_deg"]],
                                   atol=1e-9, err_msg=f"t={t}")
        compared += 1
    assert compared > 200

    for k, d in zen.items():
        r = body[k]
        np.testing.assert_allclose([float(r[c]) for c in ("qw", "qx", "qy", "qz")], d["quat_wxyz"], atol=1e-8)
        assert float(r["yaw_deg"]) == pytest.approx(d["yaw_deg"], abs=1e-6)
        assert float(r["heading_deg"]) == pytest.approx(d["heading_mag_deg"], abs=1e-6)
        assert [float(r[c]) for c in ("sigma_n_deg", "sigma_e_deg", "sigma_d_deg")] == pytest.approx(d["sigma_deg"])
        # the mounting is really there: q_wb = q_ws conj(q_bs), q_ws the sensor's attitude
        s = sensor[k]
        q_s = np.array([float(s[c]) for c in ("qw", "qx", "qy", "qz")])
        q_b = quat_mul(q_s, np.array([math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)]))
        q_b = -q_b if q_b[0] < 0.0 else q_b  # the published scalar part is >= 0
        np.testing.assert_allclose(q_b, d["quat_wxyz"], atol=1e-7)
        assert np.max(np.abs(q_s - q_b)) > 0.1


def test_a_calibration_status_change_is_published_at_once(tmp_path):
    """The pipeline's calibration event sends ``<p>/calibration`` without waiting for the
    periodic publication (here every 30 s, never during the run). A loaded calibration
    with learning off: COARSE for its first ~5 s, then GOOD, the revision unchanged."""
    from calib.model import HardSoftIron
    from calib.persistence import CalibrationRecord, save_calibration

    rec_csv = tmp_path / "rec.csv"
    assert record_cli.main(["sim://?rate=100&seed=5&scenario=tumble&realtime=0&duration=8&hard_iron=10,-5,3",
                            "-o", str(rec_csv)]) == 0
    state = tmp_path / "state"
    state.mkdir()
    save_calibration(state / "imu0.calibration.json",
                     CalibrationRecord(HardSoftIron(np.eye(3), np.array([10.0, -5.0, 3.0])), source="test"))
    port = free_port()
    cfg_path = tmp_path / "ahrs.toml"
    cfg_path.write_text(daemon_config_text(port, str(state), [
        {"name": "imu0", "url": f"file://{rec_csv}?realtime=1&speed=4", "status_interval_s": 30.0,
         "filter": {"online_calibration": False}}]))
    msgs = _run_daemon(cfg_path, port, "ahrs/imu0/**")
    att = [(i, d) for i, (k, d) in enumerate(msgs) if k == "ahrs/imu0/attitude"]
    cal = [(i, d) for i, (k, d) in enumerate(msgs) if k == "ahrs/imu0/calibration"]
    first_good = next(i for i, d in att if d["cal_status"] == CalStatus.GOOD)
    assert all(d["cal_status"] == CalStatus.COARSE for i, d in att if i < first_good)
    good = [i for i, d in cal if d["status"] == CalStatus.GOOD]
    assert good, [d["status_name"] for _, d in cal]
    # within the batch being read (at most 10 Hz); calibration messages take the priority
    # lane, so one may even arrive before the attitude of the step that changed it
    n_between = sum(1 for i, _ in att if first_good <= i < good[0])
    assert 0 <= n_between <= 100, n_between
    assert good[0] > att[0][0]  # not a message from before the run
    assert len({d["revision"] for _, d in cal}) == 1  # no new calibration: the status alone changed
