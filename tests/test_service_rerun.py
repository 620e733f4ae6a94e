"""The Rerun sink writes a real .rrd that rerun reads back (rerun.chunk.RrdReader, 0.41).

Synthetic records: a body turning in a known field, seen by a magnetometer with known
hard/soft iron; the AhrsOutput records are built directly from the truth, so every value
read back can be checked against what was logged. They reach the sink as the daemon's do,
through an output pipeline (:mod:`service.output`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from ahrs.quat import euler_deg_to_quat, quat_to_rotmat
from ahrs.types import AhrsOutput, CalibrationEstimate, CalStatus
from drivers.sample import Sample
from service.testing import read_rrd
from service.output import OutputPipeline
from service.rerun_sink import RerunSettings, RerunSink, parse_spec, raw_ellipsoid, viewer_command

FIELD_UT = 50.0
DIP_DEG = 60.0
C_TRUE = np.array([[1.10, 0.05, 0.00], [0.05, 0.92, 0.03], [0.00, 0.03, 1.02]])
B_TRUE = np.array([12.0, -7.0, 20.0])


def synthetic(duration_s: float, rate_hz: float, mag_every: int = 2, t0: float = 0.0,
              disturbed_at: set[int] | None = None):
    """(Sample, AhrsOutput) pairs of a body turning in yaw while rocking in pitch and roll."""
    m_world = FIELD_UT * np.array([math.cos(math.radians(DIP_DEG)), 0.0, math.sin(math.radians(DIP_DEG))])
    C_inv = np.linalg.inv(C_TRUE)
    records = []
    n = int(round(duration_s * rate_hz))
    for k in range(n):
        t = k / rate_hz
        yaw, pitch, roll = (40.0 * t) % 360.0, 20.0 * math.sin(0.7 * t), 30.0 * math.sin(1.1 * t)
        q = euler_deg_to_quat(yaw, pitch, roll)
        R = quat_to_rotmat(q)
        accel = R.T @ np.array([0.0, 0.0, -9.80665])
        has_mag = k % mag_every == 0
        H = C_inv @ (R.T @ m_world) + B_TRUE if has_mag else None
        sample = Sample(t_s=t0 + t, gyro_rad_s=np.zeros(3), accel_m_s2=accel, mag_uT=H, temp_C=25.0 + t)
        status = CalStatus.COARSE if t < duration_s / 2 else CalStatus.GOOD
        cal = CalibrationEstimate(
            C=C_TRUE, b_uT=B_TRUE, b_sigma_uT=np.full(3, 0.5), C_sigma=np.full((3, 3), 0.01),
            status=status, learning="learning", field_uT=FIELD_UT, dip_deg=DIP_DEG,
            coverage=min(1.0, t / duration_s), residual_pct=2.0)
        disturbed = disturbed_at is not None and k in disturbed_at
        out = AhrsOutput(
            t_s=t0 + t, quat=q, yaw_deg=yaw if yaw <= 180 else yaw - 360, pitch_deg=pitch, roll_deg=roll,
            heading_mag_deg=yaw, heading_true_deg=None, declination_deg=None,
            attitude_sigma_deg=np.array([0.5, 0.5, 2.0]), gyro_bias_rad_s=np.array([1e-3, -2e-3, 5e-4]),
            calibration=cal, mag_disturbed=disturbed, accel_disturbed=False, mag_used=has_mag and not disturbed,
            accel_used=True, mag_nis=1.5 if has_mag else None, accel_nis=2.5,
            mag_innovation_uT=np.array([0.1, -0.2, 0.3]) if has_mag else None,
            accel_innovation_m_s2=np.array([0.01, 0.02, -0.01]), at_rest=False)
        records.append((sample, out))
    return records


def feed(sink: RerunSink, pipeline: OutputPipeline, records) -> None:
    """(Sample, AhrsOutput) pairs through the device's pipeline into the sink."""
    for sample, out in records:
        sink.write(pipeline.step(sample, out))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """4 s at 200 Hz, mag at 100 Hz, one single-step magnetic disturbance at k = 301."""
    path = tmp_path_factory.mktemp("rerun") / "tmp.rrd"
    settings = RerunSettings(pose_rate_hz=30.0, cloud_rate_hz=20.0, cloud_max_points=30,
                             ellipsoid_period_s=1.0, series_send_period_s=1.0)
    records = synthetic(4.0, 200.0, disturbed_at={301})
    sink = RerunSink(f"save:{path}", app_id="ahrsd-test", recording_id="test-rec", settings=settings)
    sink.log_text("imu0", "info", "sink test started")
    pipe = OutputPipeline("imu0")
    feed(sink, pipe, records)
    feed(sink, pipe, [(Sample(t_s=math.nan), None)])  # dropped and counted
    sink.log_text("imu0", "warning", "sink test finished")
    sink.close()
    rows, static, reader = read_rrd(path)
    return {"path": path, "sink": sink, "records": records, "rows": rows, "static": static, "reader": reader,
            "settings": settings}


def test_entities_present_and_no_errors(recording):
    sink, rows, static = recording["sink"], recording["rows"], recording["static"]
    assert sink.errors == 0
    assert sink.dropped_samples == 1
    expected_temporal = [
        "world/body", "world/gravity", "world/field", "world/field_reference",
        "mag/raw", "mag/calibrated", "mag/ellipsoid", "mag/sphere", "mag/current",
        "series/attitude/euler_deg", "series/attitude/sigma_deg", "series/heading_deg",
        "series/gyro_bias_rad_s", "series/calib/hard_iron_uT", "series/calib/soft_iron_diag",
        "series/calib/quality", "series/mag/field_uT",
        "series/mag/innovation_uT", "series/mag/nis", "series/accel/innovation_m_s2", "series/accel/nis",
        "series/flags", "series/temp_C", "log",
    ]
    missing = [e for e in expected_temporal if f"/imu0/{e}" not in rows]
    assert not missing, f"missing entities: {missing}; have {sorted(rows)}"
    for e in ["world", "world/axes", "world/body/box", "world/body/axes", "mag", "series/attitude/euler_deg"]:
        assert static.get(f"/imu0/{e}", 0) >= 1, e
    # No true heading without a location: one value per heading row.
    assert {len(c["Scalars:scalars"]) for _, c in rows["/imu0/series/heading_deg"]} == {1}
    assert {len(c["Scalars:scalars"]) for _, c in rows["/imu0/series/calib/quality"]} == {3}
    assert {len(c["Scalars:scalars"]) for _, c in rows["/imu0/series/mag/field_uT"]} == {3}
    # The expected field direction is constant here: one row.
    assert len(rows["/imu0/world/field_reference"]) == 1
    reader = recording["reader"]
    assert [r.recording_id for r in reader.recordings()] == ["test-rec"]
    assert reader.recordings()[0].application_id == "ahrsd-test"
    # The default blueprint: the two 3-D views, time-series panels, the text log, sensor_time.
    origins, timelines = set(), set()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bp_chunks = reader.stream(store=reader.blueprints()[-1]).to_chunks()
    for chunk in bp_chunks:
        rb = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            origins.update(v[0] for v in rb.column("ViewBlueprint:space_origin").to_pylist() if v)
        if "TimePanelBlueprint:timeline" in rb.schema.names:
            timelines.update(v[0] for v in rb.column("TimePanelBlueprint:timeline").to_pylist() if v)
    assert {"/imu0/world", "/imu0/mag", "/imu0/log", "/imu0/series/heading_deg",
            "/imu0/series/calib/hard_iron_uT", "/imu0/series/mag/nis"} <= origins
    assert timelines == {"sensor_time"}


def test_row_counts_follow_decimation(recording):
    rows, records, settings = recording["rows"], recording["records"], recording["settings"]
    t_last = records[-1][0].t_s
    n_pose = math.floor(t_last * settings.pose_rate_hz) + 1  # one row per period, first at t = 0
    for e in ["world/body", "series/attitude/euler_deg", "series/flags", "series/calib/hard_iron_uT",
              "world/gravity", "series/temp_C"]:
        assert abs(len(rows[f"/imu0/{e}"]) - n_pose) <= 1, e
    # Mag-dependent rows only at pose times whose sample had a reading (mag at half the rate).
    n_mag = len(rows["/imu0/series/mag/field_uT"])
    assert 0.3 * n_pose <= n_mag <= 0.7 * n_pose
    assert len(rows["/imu0/mag/current"]) == n_mag == len(rows["/imu0/world/field"])
    # Clouds and ellipsoids once per ellipsoid period.
    n_ell = math.floor(t_last / settings.ellipsoid_period_s) + 1
    for e in ["mag/raw", "mag/calibrated", "mag/ellipsoid", "mag/sphere"]:
        assert len(rows[f"/imu0/{e}"]) == n_ell, e
    # The ring: cloud_rate_hz points per second, bounded by cloud_max_points.
    raw = rows["/imu0/mag/raw"]
    counts = [len(c["Points3D:positions"]) for _, c in raw]
    assert counts[0] == 1
    assert abs(counts[1] - (1 + settings.cloud_rate_hz * settings.ellipsoid_period_s)) <= 2
    assert counts[-1] == settings.cloud_max_points
    # Time series rows are multi-valued where documented.
    assert all(len(c["Scalars:scalars"]) == 3 for _, c in rows["/imu0/series/attitude/euler_deg"])
    assert all(len(c["Scalars:scalars"]) == 6 for _, c in rows["/imu0/series/calib/hard_iron_uT"])
    assert all(len(c["Scalars:scalars"]) == 5 for _, c in rows["/imu0/series/flags"])


def test_values_read_back(recording):
    rows, records = recording["rows"], recording["records"]
    by_t = {round(s.t_s, 6): (s, o) for s, o in records}
    # Transform: rerun's quaternion is xyzw, ours wxyz.
    for t, comps in rows["/imu0/world/body"][:10]:
        _, out = by_t[round(t, 6)]
        w, x, y, z = out.quat
        np.testing.assert_allclose(comps["Transform3D:quaternion"][0], [x, y, z, w], atol=1e-6)
    # Gravity in the world points down with unit length; the measured field lies on the expected one.
    for _, comps in rows["/imu0/world/gravity"]:
        np.testing.assert_allclose(comps["Arrows3D:vectors"][0], [0, 0, 1], atol=1e-5)
    expected_field = [math.cos(math.radians(DIP_DEG)), 0.0, math.sin(math.radians(DIP_DEG))]
    for _, comps in rows["/imu0/world/field"]:
        np.testing.assert_allclose(comps["Arrows3D:vectors"][0], expected_field, atol=1e-5)
    for _, comps in rows["/imu0/world/field_reference"]:
        np.testing.assert_allclose(comps["Arrows3D:vectors"][0], expected_field, atol=1e-6)
    # Euler angles and hard iron values.
    t, comps = rows["/imu0/series/attitude/euler_deg"][5]
    _, out = by_t[round(t, 6)]
    np.testing.assert_allclose(comps["Scalars:scalars"], [out.yaw_deg, out.pitch_deg, out.roll_deg], atol=1e-9)
    np.testing.assert_allclose(rows["/imu0/series/calib/hard_iron_uT"][0][1]["Scalars:scalars"],
                               [12.0, -7.0, 20.0, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(rows["/imu0/series/calib/soft_iron_diag"][0][1]["Scalars:scalars"], np.diag(C_TRUE))
    # Calibrated cloud on the sphere of the field; the raw cloud on the fitted ellipsoid.
    _, cal = rows["/imu0/mag/calibrated"][-1]
    norms = np.linalg.norm(np.array(cal["Points3D:positions"]), axis=1)
    np.testing.assert_allclose(norms, FIELD_UT, rtol=1e-5)
    _, ell = rows["/imu0/mag/ellipsoid"][-1]
    np.testing.assert_allclose(ell["Ellipsoids3D:centers"][0], B_TRUE, atol=1e-5)
    s = np.linalg.svd(np.linalg.inv(C_TRUE), compute_uv=False)
    np.testing.assert_allclose(sorted(ell["Ellipsoids3D:half_sizes"][0]), sorted(FIELD_UT * s), rtol=1e-5)
    _, sph = rows["/imu0/mag/sphere"][-1]
    np.testing.assert_allclose(sph["Ellipsoids3D:half_sizes"][0], [FIELD_UT] * 3, rtol=1e-6)


def test_raw_ellipsoid_contains_the_raw_readings():
    centre, half, q = raw_ellipsoid(C_TRUE, B_TRUE, FIELD_UT)
    R = quat_to_rotmat(q)
    rng = np.random.default_rng(3)
    m = rng.normal(size=(50, 3))
    m *= FIELD_UT / np.linalg.norm(m, axis=1, keepdims=True)
    H = m @ np.linalg.inv(C_TRUE).T + B_TRUE
    local = (H - centre) @ R  # into the ellipsoid's axes
    np.testing.assert_allclose(np.sum((local / half) ** 2, axis=1), 1.0, rtol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_disturbance_latched_and_text_lines(recording):
    rows, records = recording["rows"], recording["records"]
    t_dist = records[301][0].t_s  # one step only, between two pose rows
    flags = rows["/imu0/series/flags"]
    after = [c["Scalars:scalars"][0] for t, c in flags if t >= t_dist][0]
    before = [c["Scalars:scalars"][0] for t, c in flags if t < t_dist]
    assert after == 1.0 and set(before) == {0.0}
    texts = [(t, c["TextLog:text"][0], c["TextLog:level"][0]) for t, c in rows["/imu0/log"]]
    messages = [m for _, m, _ in texts]
    assert "sink test finished" in messages
    assert any(m.startswith("calibration none -> COARSE") for m in messages)
    assert any("-> GOOD" in m for m in messages)
    assert any(m.startswith("magnetic disturbance flagged") and lvl == "WARN" for _, m, lvl in texts)
    # the pipeline's events, one line each at the step they happened (between two pose rows)
    flagged = [t for t, m, _ in texts if m.startswith("magnetic disturbance flagged")]
    cleared = [t for t, m, _ in texts if m == "magnetic disturbance cleared"]
    assert flagged == [pytest.approx(t_dist)] and cleared == [pytest.approx(records[302][0].t_s)]
    assert [m for m in messages if m.startswith("calibration")] == [
        "calibration none -> COARSE (learning); coverage 0.00, residual 2.0 %",
        "calibration COARSE (learning) -> GOOD (learning); coverage 0.50, residual 2.0 %"]
    assert ("sink test finished", "WARN") in [(m, lvl) for _, m, lvl in texts]


def test_bad_specs_rejected(tmp_path):
    for bad in ["", "file.rrd", "save:", "save:/nonexistent-dir-xyz/a.rrd", f"save:{tmp_path}",
                "connect:http://127.0.0.1:9876", "connect:rerun+http://127.0.0.1:9876/", "spawn:abc",
                "spawn:70000", "serve"]:
        with pytest.raises(ValueError, match="Accepted forms: save:FILE.rrd"):
            RerunSink(bad)
    with pytest.raises(ValueError):
        RerunSettings(pose_rate_hz=0.0)
    with pytest.raises(ValueError):
        RerunSettings(cloud_max_points=0)
    assert parse_spec("connect").url == "rerun+http://127.0.0.1:9876/proxy"
    assert parse_spec("spawn").port == 9876


def test_connect_without_listener_is_a_clear_error():
    port = _free_port()
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=f"127.0.0.1:{port}"):
        RerunSink(f"connect:rerun+http://127.0.0.1:{port}/proxy")
    assert time.monotonic() - t0 < 2.0


def test_spawned_viewer_binds_loopback_only():
    cmd = viewer_command("rerun", 9999)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert "--port=9999" in cmd


def test_close_idempotent_and_logging_after_close_ignored(tmp_path):
    path = tmp_path / "tmp.rrd"
    sink = RerunSink(f"save:{path}")
    pipe = OutputPipeline("dev")
    feed(sink, pipe, synthetic(1.0, 100.0))
    sink.close()
    size = path.stat().st_size
    sink.close()
    feed(sink, pipe, synthetic(1.0, 100.0, t0=1.0))
    sink.log_text("dev", "info", "late")
    sink.close()
    assert sink.closed and sink.errors == 0
    assert path.stat().st_size == size
    rows, _, _ = read_rrd(path)
    assert max(t for t, _ in rows["/dev/world/body"]) < 1.0


def test_two_devices_time_reset_and_no_filter_output(tmp_path):
    path = tmp_path / "tmp.rrd"
    with RerunSink(f"save:{path}", settings=RerunSettings(series_send_period_s=0.5)) as sink:
        pipe = OutputPipeline("imu/a b")  # sanitised to imu_a_b
        feed(sink, pipe, synthetic(2.0, 100.0, t0=100.0))
        feed(sink, pipe, synthetic(1.0, 100.0, t0=0.0))  # time went back (replay restarted)
        # filter not initialised yet: sensor rows only
        feed(sink, OutputPipeline("imu1"), [(s, None) for s, _ in synthetic(1.0, 100.0)])
    assert sink.errors == 0
    rows, _, reader = read_rrd(path)
    body_t = [t for t, _ in rows["/imu_a_b/world/body"]]
    assert min(body_t) < 1.0 and max(body_t) >= 101.9
    assert any("sensor time went back" in c["TextLog:text"][0] for _, c in rows["/imu_a_b/log"])
    assert "/imu1/world/body" not in rows
    assert abs(len(rows["/imu1/series/temp_C"]) - 30) <= 1
    assert "/imu1/series/mag/field_uT" not in rows  # |M| needs a calibration
    assert len(rows["/imu1/mag/raw"]) >= 1
    assert len(reader.blueprints()) >= 1


def test_malformed_records_are_counted_not_fatal(tmp_path):
    path = tmp_path / "tmp.rrd"
    records = synthetic(2.0, 100.0)
    bad = {50: lambda o: dataclasses.replace(o, attitude_sigma_deg=np.zeros(2)),  # wrong shape
           80: lambda o: dataclasses.replace(o, calibration=dataclasses.replace(o.calibration, coverage="bad")),
           110: lambda o: dataclasses.replace(o, quat=np.array([math.nan, 0.0, 0.0, 0.0]))}
    with RerunSink(f"save:{path}", settings=RerunSettings(pose_rate_hz=1000.0)) as sink:
        feed(sink, OutputPipeline("imu0"), [(s, bad[k](o) if k in bad else o) for k, (s, o) in enumerate(records)])
    assert sink.errors == 2  # the NaN quaternion is no error: that row just has no pose
    rows, _, _ = read_rrd(path)
    assert len(rows["/imu0/world/body"]) == len(records) - 3
    assert len(rows["/imu0/series/temp_C"]) == len(records) - 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_streams_to_a_loopback_server(tmp_path):
    """A real viewer-side process (``rerun --save``) on 127.0.0.1 receives the stream."""
    rerun_exe = Path(sys.executable).with_name("rerun")
    if not rerun_exe.exists():
        pytest.skip("rerun executable not in the venv")
    port = _free_port()
    received = tmp_path / "received.rrd"
    # Own process group: the venv's `rerun` is a launcher that starts the real binary as a child.
    proc = subprocess.Popen([str(rerun_exe), "--bind", "127.0.0.1", f"--port={port}", "--save", str(received)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        else:
            pytest.fail("rerun server did not start")
        with RerunSink(f"connect:rerun+http://127.0.0.1:{port}/proxy", recording_id="conn") as sink:
            feed(sink, OutputPipeline("imu0"), synthetic(1.0, 100.0))
        assert sink.errors == 0
        rows: dict = {}
        while time.monotonic() < deadline:
            if received.exists() and received.stat().st_size > 0:
                try:
                    rows, _, _ = read_rrd(received)
                except Exception:
                    rows = {}
                if len(rows.get("/imu0/world/body", [])) >= 29:
                    break
            time.sleep(0.2)
        assert abs(len(rows["/imu0/world/body"]) - 30) <= 1
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the group of the process this test started
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def test_what_is_sent_reaches_the_file_while_the_sink_runs(tmp_path):
    """Issue 10, item 9: the SDK held what the sink sent until close (memory grew by about
    3 MB per sensor-minute with a file sink). The sink now starts a flush at every column
    send, so most of the recording is on disk before close."""
    import time

    path = tmp_path / "live.rrd"
    sink = RerunSink(f"save:{path}", settings=RerunSettings(series_send_period_s=1.0, ellipsoid_period_s=1.0,
                                                            cloud_max_points=500, cloud_rate_hz=50.0))
    feed(sink, OutputPipeline("imu0"), synthetic(30.0, 200.0))
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 50_000):
        time.sleep(0.05)
    before_close = path.stat().st_size if path.exists() else 0
    sink.close()
    after = path.stat().st_size
    assert sink.errors == 0
    assert before_close >= 0.8 * after, (before_close, after)


def test_save_rotates_into_segments_that_each_open_alone(tmp_path):
    """Issue 10 item 9: the SDK holds about 0.4 MB of memory per MB written to a file until
    that file is closed, so a long run's memory (and disk) is bounded by closing the file at
    segment_mb and starting the next; keep_segments files are kept; each file has the static
    entities and together they hold every pose row without a gap."""
    path = tmp_path / "run.rrd"
    settings = RerunSettings(pose_rate_hz=30.0, cloud_rate_hz=200.0, cloud_max_points=2000,
                             ellipsoid_period_s=0.25, series_send_period_s=0.5, segment_mb=1.0, keep_segments=3)
    sink = RerunSink(f"save:{path}", settings=settings)
    feed(sink, OutputPipeline("imu0"), synthetic(40.0, 200.0))
    sink.close()
    assert sink.errors == 0
    assert sink.segments_started >= 4  # so that the oldest were deleted
    files = [path, tmp_path / "run.1.rrd", tmp_path / "run.2.rrd"]
    assert all(f.exists() for f in files)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f.name for f in files)
    spans = []
    for f in files:
        assert f.stat().st_size < 3e6  # about segment_mb, plus what one send period adds
        rows, static, _ = read_rrd(f)
        assert static["/imu0/world"] >= 1 and static["/imu0/mag/raw"] >= 1  # each file opens alone
        body = [t for t, _ in rows["/imu0/world/body"]]
        assert body, f"{f.name} has no pose rows"
        spans.append((min(body), max(body), body))
    # oldest kept first: run.2, run.1, run; no pose rows lost between consecutive files
    (a0, a1, ta), (b0, b1, tb), (c0, c1, tc) = spans[2], spans[1], spans[0]
    assert a1 < b0 + 1e-9 and b1 < c0 + 1e-9
    assert b0 - a1 < 2.5 / 30.0 and c0 - b1 < 2.5 / 30.0
    assert c1 > 39.0


def _os_threads() -> int:
    """Threads of this process, the SDK's native ones included (``threading`` sees Python's only)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    raise RuntimeError("no Threads line in /proc/self/status")


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
def test_segments_keep_no_blueprint_streams(tmp_path):
    """Issue 10: rerun-sdk 0.41's send_blueprint leaves a blueprint stream alive per call (two
    native threads, up to 1.5 MB), and a blueprint goes into every segment: the daemon grew
    ~14 MB per simulated hour of two devices. The sink's own send frees it: no thread more
    after rotations than after the first file, and every file still has the layout."""
    path = tmp_path / "run.rrd"
    settings = RerunSettings(pose_rate_hz=30.0, cloud_rate_hz=200.0, cloud_max_points=2000,
                             ellipsoid_period_s=0.25, series_send_period_s=0.5, segment_mb=1.0, keep_segments=3)
    sink = RerunSink(f"save:{path}", settings=settings)
    records = synthetic(40.0, 200.0)
    pipe = OutputPipeline("imu0")
    feed(sink, pipe, records[:200])  # the device known, its blueprint sent, the first file written
    sink._rec.flush(timeout_sec=2.0)
    before = _os_threads()
    feed(sink, pipe, records[200:])
    sink._rec.flush(timeout_sec=2.0)
    after = _os_threads()
    rotations = sink.segments_started - 1
    sink.close()
    assert sink.errors == 0
    assert rotations >= 4
    assert after - before <= 1, f"{after - before} threads more after {rotations} segments"
    for f in (path, tmp_path / "run.1.rrd", tmp_path / "run.2.rrd"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from rerun.chunk import RrdReader

            assert len(RrdReader(f).blueprints()) >= 1, f"{f.name} has no blueprint"


def test_no_rotation_when_segment_mb_is_none(tmp_path):
    path = tmp_path / "run.rrd"
    settings = RerunSettings(cloud_rate_hz=200.0, ellipsoid_period_s=0.25, series_send_period_s=0.5, segment_mb=None)
    with RerunSink(f"save:{path}", settings=settings) as sink:
        feed(sink, OutputPipeline("imu0"), synthetic(20.0, 200.0))
    assert sink.segments_started == 1
    assert [p.name for p in tmp_path.iterdir()] == ["run.rrd"]


@pytest.mark.parametrize("bad", [{"segment_mb": 0.5}, {"segment_mb": math.inf}, {"segment_mb": True},
                                 {"keep_segments": 0}, {"keep_segments": 2.0}])
def test_segment_settings_are_checked(bad):
    with pytest.raises(ValueError):
        RerunSettings(**bad)
