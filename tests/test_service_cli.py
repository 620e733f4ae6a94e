"""The command lines: ``ahrsd`` as a real subprocess (SIGTERM, sd_notify, exit codes),
configuration errors, ``--print-config``, and ``ahrs-echo`` against a running daemon."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from calib.persistence import load_calibration
from service import daemon_cli, echo_cli
from service.config import load_config
from service.daemon import Daemon
from service.testing import client_session, daemon_config_text, free_port, query_json, wait_until

REPO = Path(__file__).resolve().parents[1]


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


def test_sigterm_stops_cleanly_within_2_s_and_saves(tmp_path):
    port = free_port()
    cfg = tmp_path / "ahrs.toml"
    # as fast as the filter goes, so that it learns the hard iron within a second or two;
    # no periodic save (1 h), so the file can only come from the shutdown save
    cfg.write_text(daemon_config_text(port, str(tmp_path / "state"), [
        {"name": "imu0", "url": "sim://?rate=200&seed=1&realtime=0", "save_interval_s": 3600.0}]))
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify_path = str(tmp_path / "notify.sock")
    notify.bind(notify_path)
    notify.settimeout(0.1)
    messages: list[str] = []
    proc = subprocess.Popen([sys.executable, "-m", "service.daemon_cli", "--config", str(cfg)], cwd=REPO,
                            env=_env(NOTIFY_SOCKET=notify_path, WATCHDOG_USEC="1000000"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    sess = None
    try:
        def pump():
            try:
                messages.append(notify.recv(4096).decode())
            except socket.timeout:
                pass
            return messages

        assert wait_until(lambda: any(m.startswith("READY=1") for m in pump()), 15.0), messages
        sess = client_session(port)

        def learned():
            pump()
            st = query_json(sess, "ahrs/imu0/status", timeout_s=1.0)
            return st and st[0]["calibration_revision"] >= 2 and st[0]

        st = wait_until(learned, 20.0, interval_s=0.2)
        assert st, "the filter did not seed a calibration"
        calfile = tmp_path / "state" / "imu0.calibration.json"
        assert not calfile.exists()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=5)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if sess is not None:
            sess.close()
    while pump() and len(messages) < 1000 and messages[-1] != "STOPPING=1":
        pass
    notify.close()
    err = proc.stderr.read().decode()
    assert rc == 0, err
    assert elapsed < 2.0, elapsed
    assert "WATCHDOG=1" in messages and "STOPPING=1" in messages, messages
    rec = load_calibration(calfile)
    np.testing.assert_allclose(rec.calibration.b_uT, [18.0, -9.0, 6.0], atol=3.0)


def test_config_error_names_key_and_line(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text('log_level = "info"\n\n[[devices]]\nurl = "sim://"\nattitude_rate_hz = 0\n')
    assert daemon_cli.main(["--config", str(p)]) == 2
    err = capsys.readouterr().err
    assert f"{p}:5: key 'devices[0].attitude_rate_hz'" in err and "> 0" in err


def test_config_error_of_a_real_subprocess(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:7447"]\nmulticast = true\n\n[[devices]]\nurl = "sim://"\n')
    r = subprocess.run([sys.executable, "-m", "service.daemon_cli", "--config", str(p)], cwd=REPO, env=_env(),
                       capture_output=True, timeout=30)
    assert r.returncode == 2
    assert f"{p}:3: key 'zenoh.multicast': unknown key" in r.stderr.decode()


def test_print_config_shows_the_overrides(tmp_path, capsys):
    assert daemon_cli.main(["--print-config", "--device", "front=sim://?rate=100", "--state-dir", str(tmp_path),
                            "--zenoh-listen", "tcp/127.0.0.1:7100", "--log-level", "debug"]) == 0
    text = capsys.readouterr().out
    d = tomllib.loads(text)
    assert d["devices"][0]["name"] == "front" and d["devices"][0]["url"] == "sim://?rate=100"
    assert d["state_dir"] == str(tmp_path) and d["zenoh"]["listen"] == ["tcp/127.0.0.1:7100"]
    assert d["log_level"] == "debug" and d["zenoh"]["scouting"] is False


def test_duration_and_bad_arguments(tmp_path, capsys):
    port = free_port()
    t0 = time.monotonic()
    assert daemon_cli.main(["--device", "sim://?rate=100&realtime=1", "--state-dir", str(tmp_path),
                            "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--duration", "0.5", "--log-level", "error"]) == 0
    assert time.monotonic() - t0 < 5
    assert daemon_cli.main(["--device", "sim://", "--duration", "-1"]) == 2
    assert daemon_cli.main(["--rerun", "sideways", "--print-config"]) == 2
    assert "--rerun" in capsys.readouterr().err


@pytest.fixture()
def small_daemon(tmp_path):
    port = free_port()
    p = tmp_path / "ahrs.toml"
    p.write_text(daemon_config_text(port, str(tmp_path / "state"), [
        {"name": "imu0", "url": "sim://?rate=200&realtime=1"},
        {"name": "bin", "url": "sim://?rate=100&realtime=1&seed=5", "encoding": "binary"}]))
    d = Daemon(load_config(p))
    d.start()
    t = threading.Thread(target=d.run_until_stopped, daemon=True)
    t.start()
    yield port
    d.request_stop()
    t.join(5)
    d.shutdown()


def test_echo_prints_one_line_per_sample(small_daemon, capsys):
    ep = f"tcp/127.0.0.1:{small_daemon}"
    assert echo_cli.main(["ahrs/imu0/attitude", "--connect", ep, "--count", "5", "--timeout", "10"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 5
    key, payload = lines[0].split(" ", 1)
    assert key == "ahrs/imu0/attitude" and "quat_wxyz" in json.loads(payload)
    assert echo_cli.main(["ahrs/bin/attitude", "--connect", ep, "--count", "2", "--timeout", "10"]) == 0
    key, payload = capsys.readouterr().out.splitlines()[0].split(" ", 1)
    assert json.loads(payload)["type"] == "attitude"  # the binary encoding, decoded


def test_echo_query_and_liveliness(small_daemon, capsys):
    ep = f"tcp/127.0.0.1:{small_daemon}"
    assert echo_cli.main(["ahrs/*/status", "--connect", ep, "--query"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sorted(line.split(" ", 1)[0] for line in lines) == ["ahrs/bin/status", "ahrs/imu0/status"]
    assert echo_cli.main(["ahrs/imu0/cmd/freeze", "--connect", ep, "--query"]) == 0
    assert '"refused"' in capsys.readouterr().out
    assert echo_cli.main(["ahrs/*/alive", "--connect", ep, "--liveliness", "--count", "2", "--timeout", "5"]) == 0
    assert sorted(capsys.readouterr().out.splitlines()) == ["ahrs/bin/alive PUT", "ahrs/imu0/alive PUT"]
    assert echo_cli.main(["ahrs/nobody/status", "--connect", ep, "--query", "--timeout", "0.5"]) == 1


def test_print_config_shows_the_filter_profile(tmp_path, capsys):
    p = tmp_path / "ahrs.toml"
    p.write_text('[[devices]]\nurl = "sim://"\n\n[devices.filter]\nprofile = "vehicle"\nmag_noise_uT = 3.0\n')
    assert daemon_cli.main(["--print-config", "--config", str(p)]) == 0
    d = tomllib.loads(capsys.readouterr().out)
    assert d["devices"][0]["filter"] == {"profile": "vehicle", "mag_noise_uT": 3.0}
    assert daemon_cli.main(["--print-config", "--device", "sim://"]) == 0
    assert tomllib.loads(capsys.readouterr().out)["devices"][0]["filter"] == {"profile": "default"}
    p.write_text('[[devices]]\nurl = "sim://"\n\n[devices.filter]\nprofile = "pocket"\n')
    assert daemon_cli.main(["--print-config", "--config", str(p)]) == 2
    err = capsys.readouterr().err
    assert f"{p}:5: key 'devices[0].filter.profile': unknown profile 'pocket' (accepted: default, vehicle)" in err


@pytest.mark.parametrize("key", ["ahrs/**/a**", "ahrs/*x", "a//b"])
def test_echo_refuses_a_bad_key_expression_with_exit_2(key, capsys):
    """Issue 10, item 5: used to end in a zenoh.ZError traceback."""
    assert echo_cli.main([key, "--count", "1", "--timeout", "0.2", "--connect", f"tcp/127.0.0.1:{free_port()}"]) == 2
    err = capsys.readouterr().err
    assert "is not a Zenoh key expression" in err and "Traceback" not in err
