"""The daemon in-process over REAL Zenoh sessions on 127.0.0.1 (multicast scouting off, free
ports): publications at the expected rate with the documented schema, queryables,
commands refused/executed, liveliness, calibration that survives restarts and corruption."""

from __future__ import annotations

import json
import logging
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
import zenoh

from calib.model import HardSoftIron
from calib.persistence import CalibrationRecord, load_calibration, save_calibration
from service.config import load_config
from service.daemon import Daemon, ExitCode, run
from service.payloads import decode_binary
from service.testing import client_session, daemon_config_text, free_port, query_json, wait_until

ATTITUDE_FIELDS = {
    "device": str, "seq": int, "t_s": float, "host_mono_s": float, "host_unix_s": float, "quat_wxyz": list,
    "yaw_deg": float, "pitch_deg": float, "roll_deg": float, "heading_mag_deg": float,
    "heading_true_deg": (float, type(None)), "declination_deg": (float, type(None)), "sigma_deg": list,
    "gyro_bias_rad_s": list, "mag_disturbed": bool, "accel_disturbed": bool, "mag_used": bool,
    "accel_used": bool, "at_rest": bool, "cal_status": int, "cal_status_name": str,
}


def _config(tmp_path, devices, commands=False, name="ahrs.toml"):
    port = free_port()
    p = tmp_path / name
    p.write_text(daemon_config_text(port, str(tmp_path / "state"), devices, commands=commands))
    return load_config(p), port


@contextmanager
def running_daemon(cfg):
    d = Daemon(cfg)
    d.start()
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("code", d.run_until_stopped()), daemon=True)
    t.start()
    try:
        yield d
    finally:
        d.request_stop("test done")
        t.join(5)
        t0 = time.monotonic()
        d.shutdown()
        result["shutdown_s"] = time.monotonic() - t0


def _kind(s) -> str:
    return str(s.kind).rsplit(".", 1)[-1]  # "PUT" / "DELETE"


class Collector:
    def __init__(self):
        self.lock = threading.Lock()
        self.samples: list[tuple[str, float, bytes, str]] = []

    def __call__(self, s):
        with self.lock:
            self.samples.append((str(s.key_expr), time.monotonic(), s.payload.to_bytes(), str(s.encoding)))

    def of(self, key, since=0.0):
        with self.lock:
            return [x for x in self.samples if x[0] == key and x[1] >= since]


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    """One daemon, three devices: full-rate JSON + imu, decimated binary, and a broken URL."""
    tmp = tmp_path_factory.mktemp("multi")
    cfg, port = _config(tmp, [
        {"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=1", "publish_imu": True},
        {"name": "imu1", "url": "sim://?rate=200&seed=2&realtime=1", "attitude_rate_hz": 50, "encoding": "binary",
         "mounting": {"yaw_deg": 90.0}},
        # a valid URL (a typo'd one is a config error now) whose device cannot open
        {"name": "broken", "url": "file:///nonexistent-dir/rec.csv", "retry_max_attempts": 1},
    ])
    with running_daemon(cfg) as d:
        sess = client_session(port)
        col = Collector()
        sub = sess.declare_subscriber("ahrs/**", col)
        alive = []
        lsub = sess.liveliness().declare_subscriber("ahrs/*/alive", lambda s: alive.append((str(s.key_expr), _kind(s))),
                                                    history=True)
        assert wait_until(lambda: col.of("ahrs/imu0/attitude") and col.of("ahrs/imu1/attitude"), 5.0)
        t_start = time.monotonic() + 0.3
        time.sleep(1.8)
        yield {"daemon": d, "session": sess, "col": col, "window": (t_start, time.monotonic()), "alive": alive,
               "port": port}
        sub.undeclare()
        lsub.undeclare()
        sess.close()


def test_attitude_at_the_filter_rate_with_the_documented_schema(multi):
    col = multi["col"]
    t0, t1 = multi["window"]
    msgs = [m for m in col.of("ahrs/imu0/attitude") if t0 <= m[1] <= t1]
    assert len(msgs) >= 50, len(msgs)
    key, _, raw, enc = msgs[-1]
    assert enc == "application/json"
    d = json.loads(raw)
    assert set(d) == set(ATTITUDE_FIELDS)
    for k, typ in ATTITUDE_FIELDS.items():
        assert isinstance(d[k], typ), (k, d[k])
    assert len(d["quat_wxyz"]) == 4 and abs(np.linalg.norm(d["quat_wxyz"]) - 1) < 1e-9
    assert 0 <= d["heading_mag_deg"] < 360 and len(d["sigma_deg"]) == 3 and d["device"] == "imu0"
    seqs = [json.loads(m[2])["seq"] for m in msgs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost on loopback
    # the filter rate on device time: one attitude per 200 Hz sample, none skipped or repeated
    ts = [json.loads(m[2])["t_s"] for m in msgs]
    np.testing.assert_allclose(np.diff(ts), 0.005, atol=1e-6)
    now = time.monotonic()
    assert all(0 <= now - json.loads(m[2])["host_mono_s"] < 10 for m in msgs[-5:])


def test_decimated_binary_attitude(multi):
    col = multi["col"]
    t0, t1 = multi["window"]
    msgs = [m for m in col.of("ahrs/imu1/attitude") if t0 <= m[1] <= t1]
    assert len(msgs) >= 12, len(msgs)
    assert msgs[-1][3] == "application/octet-stream"
    d = decode_binary(msgs[-1][2])
    assert d["type"] == "attitude" and abs(np.linalg.norm(d["quat_wxyz"]) - 1) < 1e-9
    ts = [decode_binary(m[2])["t_s"] for m in msgs]
    assert np.allclose(np.diff(ts), 0.02, atol=1e-6)  # every 4th sample of 200 Hz, on device time
    seqs = [decode_binary(m[2])["seq"] for m in msgs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_imu_status_and_calibration_publications(multi):
    col = multi["col"]
    t0, t1 = multi["window"]
    imu = [m for m in col.of("ahrs/imu0/imu") if t0 <= m[1] <= t1]
    assert len(imu) >= 50, len(imu)
    # every input sample is published, on device time (200 Hz: 5 ms steps)
    np.testing.assert_allclose(np.diff([json.loads(m[2])["t_s"] for m in imu]), 0.005, atol=1e-6)
    d = json.loads(imu[-1][2])
    assert len(d["gyro_rad_s"]) == 3 and len(d["accel_m_s2"]) == 3 and d["calibrated"] is True
    assert abs(np.linalg.norm(d["accel_m_s2"]) - 9.8) < 3.0
    assert not col.of("ahrs/imu1/imu")  # publish_imu is off there
    status = [json.loads(m[2]) for m in col.of("ahrs/imu0/status")]
    assert len(status) >= 1
    st = status[-1]
    assert st["state"] == "streaming" and st["connected"] and st["streaming"]
    # input_rate_hz is samples per host second: measured, so only its sign is certain here; a
    # real-time source can never have delivered more than its rate times the time it has run
    assert st["input_rate_hz"] > 0 and st["uptime_s"] > 0
    assert st["samples"] <= st["uptime_s"] * 200.0 + 1
    assert st["filter"]["initialised"] and st["filter"]["health"] in ("ok", "uncertain")
    assert "publish_queue_attitude" not in st["drops"] or st["drops"]["publish_queue_attitude"] == 0
    cal = [json.loads(m[2]) for m in col.of("ahrs/imu0/calibration")]
    assert cal and np.array(cal[-1]["C"]).shape == (3, 3) and cal[-1]["learning_enabled"] is True


def test_queryables_answer(multi):
    sess = multi["session"]
    (st,) = query_json(sess, "ahrs/imu0/status")
    assert st["device"] == "imu0" and st["samples"] > 100
    (cal,) = query_json(sess, "ahrs/imu1/calibration")
    assert len(cal["b_uT"]) == 3 and cal["status_name"] in ("UNCALIBRATED", "COARSE", "GOOD", "EXCELLENT")
    (conf,) = query_json(sess, "ahrs/imu1/config")
    assert conf["device"]["name"] == "imu1" and conf["device"]["encoding"] == "binary"
    assert conf["device"]["mounting"] == {"yaw_deg": 90.0, "pitch_deg": 0.0, "roll_deg": 0.0}
    assert conf["commands"] == {"enabled": False}
    replies = list(sess.get("ahrs/*/status", timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE))
    assert all(r.ok is not None for r in replies)
    assert sorted(str(r.ok.key_expr) for r in replies) == ["ahrs/broken/status", "ahrs/imu0/status", "ahrs/imu1/status"]


def test_a_failing_device_does_not_stop_the_others(multi):
    (st,) = query_json(multi["session"], "ahrs/broken/status")
    assert st["state"] == "failed" and "nonexistent-dir" in st["last_error"]
    assert not st["streaming"]
    assert multi["daemon"].workers["imu0"].state == "streaming"


def test_commands_are_refused_when_disabled(multi):
    (r,) = query_json(multi["session"], "ahrs/imu0/cmd/freeze")
    assert r["ok"] is False and "disabled" in r["refused"] and r["command"] == "freeze"
    assert multi["daemon"].workers["imu0"].filter.learning_enabled is True


def test_liveliness_of_streaming_devices(multi):
    sess = multi["session"]
    tokens = sorted(str(r.ok.key_expr) for r in sess.liveliness().get("ahrs/*/alive", timeout=2.0) if r.ok)
    assert tokens == ["ahrs/imu0/alive", "ahrs/imu1/alive"]
    assert ("ahrs/imu0/alive", "PUT") in multi["alive"]


def test_commands_when_enabled_and_liveliness_goes_away(tmp_path):
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=4&realtime=1"}], commands=True)
    good = tmp_path / "good.json"
    save_calibration(good, CalibrationRecord(HardSoftIron(np.eye(3) * 0.98, np.array([12.0, -7.0, 4.0])),
                                             field_uT=49.0, source="fit:ellipsoid"))
    events = []
    sess = client_session(port)
    try:
        with running_daemon(cfg):
            lsub = sess.liveliness().declare_subscriber("ahrs/imu0/alive", lambda s: events.append(_kind(s)))
            (r,) = query_json(sess, "ahrs/imu0/cmd/freeze")
            assert r == {"ok": True, "learning_enabled": False, "message": "learning frozen", "command": "freeze",
                         "device": "imu0"}
            (cal,) = query_json(sess, "ahrs/imu0/calibration")
            assert cal["learning_enabled"] is False
            (r,) = query_json(sess, "ahrs/imu0/cmd/unfreeze")
            assert r["ok"] and r["learning_enabled"] is True
            (r,) = query_json(sess, f"ahrs/imu0/cmd/load?path={good}")
            assert r["ok"] and r["b_uT"] == [12.0, -7.0, 4.0]
            (cal,) = query_json(sess, "ahrs/imu0/calibration")
            np.testing.assert_allclose(cal["b_uT"], [12.0, -7.0, 4.0])
            # GOOD once it has been seen to explain the readings; until then COARSE, saying so
            assert cal["field_uT"] is not None
            assert cal["status"] >= 2 or "readings" in cal["status_reason"], cal["status_reason"]
            (r,) = query_json(sess, "ahrs/imu0/cmd/load", payload=json.dumps({"path": str(tmp_path / "missing.json")}))
            assert r["ok"] is False and "missing.json" in r["refused"]
            (r,) = query_json(sess, "ahrs/imu0/cmd/save")
            assert r["ok"] and r["message"] == "saved"
            saved = load_calibration(r["file"])
            np.testing.assert_allclose(saved.calibration.b_uT, [12.0, -7.0, 4.0])
            (r,) = query_json(sess, "ahrs/imu0/cmd/write_device")
            assert r["ok"] is False and "VN-100" in r["refused"]
            (r,) = query_json(sess, "ahrs/imu0/cmd/reset_calibration")
            assert r["ok"]
            (cal,) = query_json(sess, "ahrs/imu0/calibration")
            np.testing.assert_allclose(cal["b_uT"], 0.0)
            assert cal["status"] == 0
            (r,) = query_json(sess, "ahrs/imu0/cmd/selfdestruct")
            assert r["ok"] is False and "unknown command" in r["refused"]
            assert wait_until(lambda: "PUT" in events or sess.liveliness().get("ahrs/imu0/alive", timeout=0.5), 2.0)
        assert wait_until(lambda: "DELETE" in events, 2.0), events
        assert not [r for r in sess.liveliness().get("ahrs/imu0/alive", timeout=0.5) if r.ok]
        lsub.undeclare()
    finally:
        sess.close()


def test_liveliness_disappears_when_the_device_stops_streaming(tmp_path):
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&realtime=1&duration=1.5"},
                                   {"name": "imu1", "url": "sim://?rate=200&realtime=1&seed=2"}])
    sess = client_session(port)
    events = []
    try:
        lsub = sess.liveliness().declare_subscriber("ahrs/imu0/alive", lambda s: events.append(_kind(s)), history=True)
        with running_daemon(cfg) as d:
            assert wait_until(lambda: "PUT" in events, 3.0), events
            assert wait_until(lambda: "DELETE" in events, 3.0), events  # the sim ended after 1.5 s
            assert d.workers["imu0"].state == "ended" and d.workers["imu1"].state == "streaming"
        lsub.undeclare()
    finally:
        sess.close()


@pytest.mark.slow
def test_restart_keeps_the_learned_calibration(tmp_path):
    # 1st run: 40 simulated seconds as fast as the filter goes; the daemon ends with the source
    # (paced, it could not end before 40 s had passed)
    cfg, _ = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=0&duration=40"}])
    t0 = time.monotonic()
    assert run(cfg) == ExitCode.OK
    assert time.monotonic() - t0 < 39.0
    path = tmp_path / "state" / "imu0.calibration.json"
    rec = load_calibration(path)
    assert rec.source == "online" and rec.device == "imu0"
    np.testing.assert_allclose(rec.calibration.b_uT, [18.0, -9.0, 6.0], atol=1.5)  # the sim's hard iron
    # 2nd run: starts with it
    cfg2, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=1"}], name="b.toml")
    with running_daemon(cfg2):
        sess = client_session(port)
        try:
            (cal,) = query_json(sess, "ahrs/imu0/calibration")
        finally:
            sess.close()
    np.testing.assert_allclose(cal["b_uT"], rec.calibration.b_uT, atol=1e-9)
    # a loaded calibration is GOOD once it explains the readings (COARSE, saying why, until then)
    assert cal["status"] >= 2 or "readings" in cal["status_reason"], cal["status_reason"]


def test_a_corrupt_calibration_file_is_survived(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="ahrsd")
    state = tmp_path / "state"
    state.mkdir()
    main = state / "imu0.calibration.json"
    save_calibration(main, CalibrationRecord(HardSoftIron(np.eye(3), np.array([5.0, 5.0, 5.0])), source="online"))
    main.replace(state / "imu0.calibration.json.bak")  # the previous good one
    main.write_bytes(b'{"schema_version": 1, "C": [[1.0, 0.0, 0.0], [0.0, 1.0')  # torn
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=1"}])
    with running_daemon(cfg) as d:
        sess = client_session(port)
        try:
            (cal,) = query_json(sess, "ahrs/imu0/calibration")
            assert wait_until(lambda: d.workers["imu0"].state == "streaming", 3.0)
        finally:
            sess.close()
    np.testing.assert_allclose(cal["b_uT"], [5.0, 5.0, 5.0])
    aside = [p.name for p in state.iterdir() if ".corrupt-" in p.name]
    assert len(aside) == 1 and aside[0].startswith("imu0.calibration.json.corrupt-")
    assert any("moved aside" in r.getMessage() for r in caplog.records)


def test_zenoh_port_in_use_is_exit_code_4(tmp_path):
    cfg, port = _config(tmp_path, [{"url": "sim://?realtime=1"}])
    with running_daemon(cfg):
        assert run(cfg) == ExitCode.ZENOH


def test_all_devices_failed_is_exit_code_3(tmp_path):
    cfg, _ = _config(tmp_path, [{"name": "a", "url": "file:///nonexistent-dir/rec.csv", "retry_max_attempts": 1},
                                {"name": "b", "url": "vn100:///dev/ahrsd-test-no-such-port", "retry_delay_s": 0.05,
                                 "retry_max_attempts": 2}])
    t0 = time.monotonic()
    assert run(cfg, duration_s=10) == ExitCode.ALL_DEVICES_FAILED
    assert time.monotonic() - t0 < 9.5  # it gave up before the 10 s run ended


def test_publishing_never_blocks_the_filter_queue_drops_oldest(tmp_path):
    """A tiny publication queue and a source far faster than real time: the device thread goes
    on at full speed, the queue drops the oldest and counts them in status."""
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=1000&realtime=0&duration=4"}])
    import dataclasses

    cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, queue_size=4))
    sess = client_session(port)
    got = []
    try:
        sub = sess.declare_subscriber("ahrs/imu0/attitude", lambda s: got.append(1))
        with running_daemon(cfg) as d:
            w = d.workers["imu0"]
            assert wait_until(lambda: w.state == "ended", 15.0)
            stats = d.channels["imu0"].stats
        sub.undeclare()
    finally:
        sess.close()
    assert w.samples == 4000
    # status and calibration messages are never dropped behind attitude (issue 10, item 6)
    assert set(stats["dropped_oldest"]) <= {"attitude", "imu"}
    assert stats["published"].get("status", 0) >= 1 and stats["published"].get("calibration", 0) >= 1
    dropped = stats["dropped_oldest"].get("attitude", 0)
    assert stats["queue_high_water"] <= 4
    assert dropped + stats["published"].get("attitude", 0) + stats["queue_len"] >= 3999 - 4
    # the status snapshot was taken just before the last status was queued (which may drop one more)
    assert dropped - 2 <= w.status_snapshot()["drops"].get("publish_queue_attitude", 0) <= dropped


def test_rerun_recording_of_two_devices(tmp_path):
    """``rerun.spec = save:FILE``: a real .rrd, read back with rerun's own reader."""
    import dataclasses
    import warnings

    from rerun.chunk import RrdReader

    rrd = tmp_path / "ahrsd.rrd"
    cfg, _ = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=0&duration=3"},
                                {"name": "imu1", "url": "sim://?rate=200&seed=2&realtime=0&duration=3", "rerun": False},
                                {"name": "imu2", "url": "sim://?rate=100&seed=3&realtime=0&duration=3"}])
    cfg = dataclasses.replace(cfg, rerun=dataclasses.replace(cfg.rerun, spec=f"save:{rrd}"))
    assert run(cfg) == ExitCode.OK
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = RrdReader(rrd).stream().to_chunks()
    roots = {c.entity_path.strip("/").split("/")[0] for c in chunks}
    assert {"imu0", "imu2"} <= roots and "imu1" not in roots
    series = [c for c in chunks if c.entity_path.startswith("/imu0/series/attitude") and not c.is_static]
    assert sum(c.num_rows for c in series) > 10


def test_zenoh_passthrough_file_and_keys(tmp_path):
    import dataclasses

    from service.config import parse_config

    port = free_port()
    zfile = tmp_path / "zenoh.json5"
    zfile.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:%d"] },\n'
                     '  scouting: { multicast: { enabled: false } } }\n' % port)
    cfg = parse_config({"state_dir": str(tmp_path / "s"), "log_level": "warning",
                        "zenoh": {"config_file": str(zfile), "json5": {"transport/unicast/max_links": "2"}},
                        "devices": [{"url": "sim://?rate=100&realtime=1"}]})
    with running_daemon(cfg):
        sess = client_session(port)
        try:
            (st,) = query_json(sess, "ahrs/imu0/status")
        finally:
            sess.close()
    assert st["device"] == "imu0"
    bad = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, json5=(("no/such/key", "1"),)))
    assert run(bad) == ExitCode.CONFIG
    missing = dataclasses.replace(cfg, zenoh=dataclasses.replace(cfg.zenoh, config_file=tmp_path / "nope.json5"))
    assert run(missing) == ExitCode.CONFIG


class _HangingDevice:
    """A stand-in for one of OUR drivers with a bug: read() never returns until close()."""

    url = "hang://"
    name = "hang"

    def __init__(self):
        self._closed = threading.Event()

    def read(self, timeout_s):
        from drivers.base import DeviceClosed

        self._closed.wait()
        raise DeviceClosed("closed")

    def close(self):
        self._closed.set()

    @property
    def stats(self):
        return {}

    @property
    def connected(self):
        return not self._closed.is_set()


@pytest.mark.slow
def test_watchdog_pings_only_while_device_threads_loop(tmp_path):
    import socket

    from drivers import open_device

    def notify_run(opener):
        sock_path = str(tmp_path / f"n{time.monotonic_ns()}.sock")
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        srv.bind(sock_path)
        srv.settimeout(0.05)
        cfg, _ = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=100&realtime=1"}],
                         name=f"{time.monotonic_ns()}.toml")
        env = {"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "400000"}
        d = Daemon(cfg, opener=opener, env=env)
        d.start()
        t = threading.Thread(target=d.run_until_stopped, daemon=True)
        t.start()
        msgs = []
        start = time.monotonic()
        while time.monotonic() < start + 2.6:
            try:
                msgs.append((time.monotonic() - start, srv.recv(1024).decode()))
            except socket.timeout:
                pass
        t0 = time.monotonic()
        d.request_stop()
        t.join(3)
        d.shutdown()
        stop_s = time.monotonic() - t0
        srv.close()
        return msgs, stop_s

    def pings(msgs, after_s):
        return [t for t, m in msgs if m == "WATCHDOG=1" and t >= after_s]

    msgs, _ = notify_run(open_device)
    assert msgs[0][1].startswith("READY=1") and len(pings(msgs, 1.5)) >= 3  # every 0.2 s
    msgs, stop_s = notify_run(lambda url: _HangingDevice())
    # heartbeat older than 1 s (the floor of the stuck threshold): the pings stop
    assert msgs[0][1].startswith("READY=1") and pings(msgs, 0.0) and not pings(msgs, 1.5)
    assert stop_s < 2.0  # close() unblocks the read


def test_vn100_over_a_pty_write_device_and_unplug_replug(tmp_path):
    """Real VN-100 protocol bytes through a pty (drivers.fake_vn100): the daemon streams,
    writes the calibration into the device on command, and its liveliness token goes when
    the cable is pulled and comes back when the driver has reopened the port."""
    from drivers.fake_vn100 import FakeVn100

    with FakeVn100(binary=True, rate_hz=200, seed=4) as fake:
        cfg, port = _config(tmp_path, [{"name": "vn", "url": f"vn100+binary://{fake.port_path}"}], commands=True)
        events = []
        sess = client_session(port)
        try:
            lsub = sess.liveliness().declare_subscriber("ahrs/vn/alive", lambda s: events.append(_kind(s)), history=True)
            with running_daemon(cfg) as d:
                assert wait_until(lambda: events.count("PUT") == 1, 8.0), events
                (r,) = query_json(sess, "ahrs/vn/cmd/write_device?save=true")
                assert r["ok"] is True and r["saved_in_device"] is True, r
                assert fake.saves == 1
                fake.unplug()
                assert wait_until(lambda: "DELETE" in events, 5.0), events
                st = wait_until(lambda: [x for x in query_json(sess, "ahrs/vn/status")
                                         if x["state"] in ("disconnected", "stalled")], 2.0)
                assert st and not st[0]["streaming"]
                (r,) = query_json(sess, "ahrs/vn/cmd/write_device")
                assert r["ok"] is False and "not connected" in r["refused"]
                fake.replug()
                assert wait_until(lambda: events.count("PUT") == 2, 10.0), events
                assert d.workers["vn"].state == "streaming"
            lsub.undeclare()
        finally:
            sess.close()


def test_a_failed_save_shows_in_status(tmp_path):
    """Issue 10, item 6: a save that fails used to leave calibration_saves unchanged and
    last_error null: now calibration_save_errors counts it and calibration_save_error says
    why, until a save succeeds."""
    blocker = tmp_path / "cal-is-a-dir.json"
    blocker.mkdir()  # the calibration file's path is a directory: every save fails
    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&realtime=1",
                                    "calibration_file": str(blocker)}], commands=True)
    with running_daemon(cfg) as d:
        w = d.workers["imu0"]
        assert wait_until(lambda: w.state == "streaming", 10.0)
        assert w.status_snapshot()["calibration_save_error"] is None
        sess = client_session(port)
        try:
            (reply,) = query_json(sess, "ahrs/imu0/cmd/save")
            assert reply["ok"] is False and str(blocker) in reply["error"]
            assert wait_until(lambda: w.status_snapshot()["calibration_save_errors"] >= 1, 5.0)
            st = w.status_snapshot()
            (published,) = query_json(sess, "ahrs/imu0/status")
        finally:
            sess.close()
    assert st["calibration_save_error"] is not None and str(blocker) in st["calibration_save_error"]
    assert st["calibration_saves"] == 0
    assert published["calibration_save_errors"] >= 1 and published["calibration_save_error"]


@pytest.mark.parametrize("content", [b"", b"\x00\xff\xfe" * 100])
def test_an_empty_or_binary_recording_fails_at_once_instead_of_retrying_forever(tmp_path, content):
    """Issue 10, item 8: file:// retried an empty or binary file for ever."""
    from drivers import open_device
    from drivers.base import DeviceContentError

    rec = tmp_path / "rec.csv"
    rec.write_bytes(content)
    with pytest.raises(DeviceContentError, match="is not a recording"):
        open_device(f"file://{rec}")
    cfg, _ = _config(tmp_path, [{"name": "a", "url": f"file://{rec}", "retry_delay_s": 0.05}])
    t0 = time.monotonic()
    assert run(cfg, duration_s=10) == ExitCode.ALL_DEVICES_FAILED
    assert time.monotonic() - t0 < 5.0


@pytest.fixture()
def read_only_state_dir(tmp_path):
    """A real read-only file system holding a good calibration: a tmpfs, written, then
    remounted read-only (skipped where this process may not mount)."""
    import shutil
    import subprocess

    from calib.model import HardSoftIron
    from calib.persistence import CalibrationRecord, save_calibration

    d = tmp_path / "ro-state"
    d.mkdir()
    if shutil.which("mount") is None or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(d)],
                                                       capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs CAP_SYS_ADMIN)")
    try:
        save_calibration(d / "imu0.calibration.json",
                         CalibrationRecord(HardSoftIron(np.eye(3), np.array([10.0, -5.0, 3.0])), field_uT=50.0,
                                           source="test"))
        assert subprocess.run(["mount", "-o", "remount,ro", str(d)], capture_output=True).returncode == 0
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def test_a_read_only_state_dir_loads_its_calibration_and_runs_without_saving(tmp_path, read_only_state_dir):
    """Issue 10, item 8: a read-only state directory exited 5 although a good calibration
    could be loaded. Now: a warning, the calibration loaded, nothing saved, and status says
    so."""
    import dataclasses

    cfg, port = _config(tmp_path, [{"name": "imu0", "url": "sim://?rate=200&realtime=1&hard_iron=10,-5,3"}],
                        commands=True)
    cfg = dataclasses.replace(cfg, state_dir=read_only_state_dir)
    before = sorted(p.name for p in read_only_state_dir.iterdir())
    with running_daemon(cfg) as d:
        w = d.workers["imu0"]
        assert wait_until(lambda: w.state == "streaming", 10.0)
        np.testing.assert_allclose(w.filter.calibration_estimate().b_uT, [10.0, -5.0, 3.0])  # loaded
        sess = client_session(port)
        try:
            (st,) = query_json(sess, "ahrs/imu0/status")
            (reply,) = query_json(sess, "ahrs/imu0/cmd/save")
        finally:
            sess.close()
    assert "saving off" in st["calibration_save_error"] and "not writable" in st["calibration_save_error"]
    assert reply["ok"] is False and "not writable" in reply["error"]
    assert sorted(p.name for p in read_only_state_dir.iterdir()) == before
