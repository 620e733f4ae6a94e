"""Device URLs: every documented form parses; unknown schemes and bad values are clear errors."""

from __future__ import annotations

import pytest

from drivers import DeviceContentError, DeviceOpenError, DeviceUrlError, NotSupportedError, open_device, parse_device_url
from drivers.url import EXAMPLES


@pytest.mark.parametrize(
    "url,kind,port,params",
    [
        ("vn100:///dev/ttyUSB0?baud=115200&rate=200&output=imu", "vn100", "/dev/ttyUSB0",
         {"baud": 115200, "rate": 200, "output": "imu"}),
        ("vn100+binary:///dev/ttyUSB0", "vn100+binary", "/dev/ttyUSB0", {}),
        ("vn100+binary:///dev/serial/by-id/usb-FTDI_X-if00-port0?rate=400&output=imu_quat", "vn100+binary",
         "/dev/serial/by-id/usb-FTDI_X-if00-port0", {"rate": 400, "output": "imu_quat"}),
        ("vn100+ascii:///dev/ttyS1", "vn100", "/dev/ttyS1", {}),
        ("vn100:/dev/ttyUSB1", "vn100", "/dev/ttyUSB1", {}),
        ("vn100:///tmp/my%20port", "vn100", "/tmp/my port", {}),
        ("csv+serial:///dev/ttyACM0?baud=115200&columns=t,gx,gy,gz,ax,ay,az,mx,my,mz", "csv+serial",
         "/dev/ttyACM0", {"baud": 115200, "columns": ("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz")}),
        ("vn100+socket://127.0.0.1:5000", "vn100", "socket://127.0.0.1:5000", {}),
        ("vn100+binary+socket://127.0.0.1:5001?timeout=0.2", "vn100+binary", "socket://127.0.0.1:5001",
         {"timeout": 0.2}),
        ("csv+serial+loop://?columns=gx,gy,gz", "csv+serial", "loop://", {"columns": ("gx", "gy", "gz")}),
        ("vn100:loop://", "vn100", "loop://", {}),
        ("vn100:socket://127.0.0.1:5000?checksum=16", "vn100", "socket://127.0.0.1:5000", {"checksum": "16"}),
        ("vn100:rfc2217://10.0.0.2:4000", "vn100", "rfc2217://10.0.0.2:4000", {}),
        ("sim://?rate=200&seed=1&scenario=mixed&hard_iron=10,-5,3&realtime=1", "sim", None,
         {"rate": 200.0, "seed": 1, "scenario": "mixed", "hard_iron": (10.0, -5.0, 3.0), "realtime": True}),
        ("sim://", "sim", None, {}),
        ("sim:?realtime=0&duration=5&noise=0", "sim", None, {"realtime": False, "duration": 5.0, "noise": False}),
        ("file://recording.csv", "file", "recording.csv", {}),
        ("file://logs/run1.csv?realtime=1&speed=2", "file", "logs/run1.csv", {"realtime": True, "speed": 2.0}),
        ("file:///var/lib/ahrs/run.csv", "file", "/var/lib/ahrs/run.csv", {}),
    ],
)
def test_documented_forms(url, kind, port, params):
    spec = parse_device_url(url)
    assert (spec.kind, spec.port, spec.params) == (kind, port, params)


def test_readme_examples_all_parse():
    for url in EXAMPLES:
        parse_device_url(url)


@pytest.mark.parametrize(
    "url,needle",
    [
        ("", "accepted"),
        ("ttyUSB0", "no scheme"),
        ("serial:///dev/ttyUSB0", "unknown device scheme 'serial'"),
        ("vn200:///dev/ttyUSB0", "accepted: vn100:///dev/ttyUSB0"),
        ("vn100+tcp://host:1", "unknown transport 'tcp'; accepted: socket, rfc2217, loop"),
        ("vn100://ttyUSB0", "three slashes"),
        ("vn100:///", "no device path"),
        ("vn100:ttyUSB0", "expected ///path or a pyserial URL"),
        ("vn100:///dev/x?rate=300", "not one of 1, 2, 4, 5, 10, 20, 25, 40, 50, 100, 200"),
        ("vn100+binary:///dev/x?rate=300", "800 Hz / an integer divisor"),
        ("vn100:///dev/x?output=imu_quat", "not one of imu, ymr, qmr, mar"),
        ("vn100:///dev/x?baud=1234", "not one of 9600"),
        ("vn100:///dev/x?bogus=1", "unknown parameter 'bogus' for vn100; accepted: baud"),
        ("vn100:///dev/x?rate", "needs a value"),
        ("vn100:///dev/x?rate=10&rate=20", "given twice"),
        ("csv+serial:///dev/x?columns=t,gx,gy", "only part of gx,gy,gz"),
        ("csv+serial:///dev/x?columns=t,gx,gy,gz,wx", "unknown column(s) ['wx']"),
        ("csv+serial:///dev/x?columns=t,t,gx,gy,gz", "named twice"),
        ("sim://?scenario=flying", "'flying' is not one of tumble"),
        ("sim://?hard_iron=1,2", "expected 3 comma-separated numbers"),
        ("sim://?rate=0", "outside"),
        ("sim://?realtime=maybe", "not a boolean"),
        ("sim://somewhere", "takes no path"),
        ("file://", "no file path"),
        ("file://x.csv?speed=0", "outside"),
    ],
)
def test_errors_say_what_is_accepted(url, needle):
    with pytest.raises(DeviceUrlError) as e:
        parse_device_url(url)
    assert needle in str(e.value)
    assert isinstance(e.value, ValueError)


def test_sim_settings_errors_surface_as_url_errors():
    with pytest.raises(DeviceUrlError, match="positive definite"):
        open_device("sim://?soft_iron=1,0,0,0,-1,0,0,0,1")


def test_open_errors(tmp_path):
    with pytest.raises(DeviceOpenError):
        open_device(f"vn100://{tmp_path}/no-such-tty")
    with pytest.raises(DeviceOpenError):
        open_device(f"file://{tmp_path}/missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b,c\n1,2,3\n")
    # a file that is no recording will not become one on a retry: not an OSError
    with pytest.raises(DeviceContentError, match="not a recording"):
        open_device(f"file://{bad}")
    assert isinstance(DeviceOpenError("x"), OSError) and not isinstance(DeviceContentError("x"), OSError)


def test_write_mag_calibration_is_vn100_only():
    from calib.model import HardSoftIron

    with open_device("sim://?realtime=0") as dev:
        with pytest.raises(NotSupportedError, match="VN-100 devices only"):
            dev.write_mag_calibration(HardSoftIron.identity())
