"""``status`` and ``calibration`` are never lost behind attitude (issue 10, the soak's lost message).

A real :class:`service.zenoh_io.DeviceChannel` in a client session connected to a real
subscriber session on 127.0.0.1 (multicast scouting off). The channel is flooded with
attitude while the subscriber's callback is slow for a while, so the transport's queues
fill; every status and calibration message the channel counts as published must still
arrive, in order, numbered without gaps (``seq``). With Zenoh's default congestion control
(DROP) about half of them were discarded by the transport after being counted.
"""

from __future__ import annotations

import json
import threading
import time

import zenoh

from ahrs.quat import euler_deg_to_quat
from service.echo_cli import client_config
from service.output import OutputPipeline
from service.testing import free_port, wait_until
from service.zenoh_io import DeviceChannel
from tests.test_service_output import _output, _sample

SLOW_S = 2.0  # the subscriber takes 2 ms per attitude message for this long
FLOOD_S = 3.0


def test_status_and_calibration_survive_a_slow_subscriber():
    port = free_port()
    sub_sess = zenoh.open(client_config([], listen=[f"tcp/127.0.0.1:{port}"]))
    lock = threading.Lock()
    got: dict[str, list[dict]] = {"status": [], "calibration": []}
    n_attitude = [0]
    slow_until = [float("inf")]

    def on_sample(s) -> None:
        kind = str(s.key_expr).rsplit("/", 1)[-1]
        if kind == "attitude":
            n_attitude[0] += 1
            if time.monotonic() < slow_until[0]:
                time.sleep(0.002)
        elif kind in got:
            with lock:
                got[kind].append(json.loads(s.payload.to_bytes()))

    sub = sub_sess.declare_subscriber("ahrs/**", on_sample)
    conf = client_config([f"tcp/127.0.0.1:{port}"])
    conf.insert_json5("mode", '"client"')
    pub_sess = zenoh.open(conf)
    ch = DeviceChannel(pub_sess, "imu0", "ahrs/imu0", binary=True, queue_size=1000, publish_imu=False,
                       status_fn=dict, calibration_fn=dict, config_fn=dict, command_fn=lambda *a: None)
    try:
        rec = OutputPipeline("imu0").step(_sample(0.01), _output(euler_deg_to_quat(10.0, 0.0, 0.0), t=0.01),
                                          1.0, 2.0)
        # the first status arrives: the route is up before the flood
        ch.publish_status({"i": 0})
        assert wait_until(lambda: got["status"], 5.0), "no route to the subscriber"
        slow_until[0] = time.monotonic() + SLOW_S
        end = time.monotonic() + FLOOD_S
        i = 0
        while time.monotonic() < end:
            for _ in range(300):
                ch.write(rec)
            i += 1
            if i % 10 == 0:
                ch.publish_status({"i": i})
                ch.publish_calibration({"i": i})
            time.sleep(0.01)
        # let the queue empty: then every status/calibration counted has been put
        assert wait_until(lambda: len(ch.queue) == 0, 10.0) is not None
        published = dict(ch.published)
        assert published["status"] >= 10 and published["calibration"] >= 10, published
        assert n_attitude[0] > 0
        # wait for the subscriber to drain what the transport holds
        wait_until(lambda: len(got["status"]) >= published["status"]
                   and len(got["calibration"]) >= published["calibration"], 20.0)
        with lock:
            for kind in ("status", "calibration"):
                seqs = [d["seq"] for d in got[kind]]
                assert seqs == list(range(published[kind])), (kind, len(seqs), published[kind])
    finally:
        ch.close()
        sub.undeclare()
        pub_sess.close()
        sub_sess.close()
