"""Helpers for tests and benchmarks that talk to a real ``ahrsd`` over real Zenoh on loopback,
read real ``.rrd`` files and feed real bytes through a pty.

Nothing here is used by the daemon itself.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
import tty
from collections import defaultdict
from typing import Any, Callable, Iterator

import zenoh

from service.echo_cli import client_config

__all__ = ["free_port", "client_session", "wait_until", "query_json", "daemon_config_text", "pty_pair",
           "collect_samples", "read_rrd"]


@contextlib.contextmanager
def pty_pair() -> Iterator[tuple[int, str]]:
    """(master fd, slave path) of a raw pty; the test writes to the master."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        yield master, os.ttyname(slave)
    finally:
        for fd in (master, slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def collect_samples(dev: Any, n: int, timeout_s: float = 3.0) -> list:
    """Read ``dev`` until ``n`` samples came (or the timeout, which ends a failing test)."""
    out: list = []
    end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        out += dev.read(0.1)
    return out


def read_rrd(path: Any) -> tuple[dict[str, list[tuple[float, dict]]], dict[str, int], Any]:
    """A real ``.rrd`` read back with ``rerun.chunk.RrdReader``: temporal rows per entity
    as (sensor_time_s, {component: value}) sorted by time, static row counts, the reader."""
    import warnings

    import pyarrow as pa
    from rerun.chunk import RrdReader

    rows: dict[str, list[tuple[float, dict]]] = defaultdict(list)
    static: dict[str, int] = defaultdict(int)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # files streamed through a server have no footer
        reader = RrdReader(path)
        chunks = reader.stream().to_chunks()
    for chunk in chunks:
        if chunk.is_static:
            static[chunk.entity_path] += chunk.num_rows
            continue
        rb = chunk.to_record_batch()
        if "sensor_time" not in rb.schema.names:
            continue
        times_ns = rb.column("sensor_time").cast(pa.int64()).to_pylist()
        comps = {k: rb.column(k).to_pylist() for k in rb.schema.names if ":" in k}
        for i, t_ns in enumerate(times_ns):
            rows[chunk.entity_path].append((t_ns * 1e-9, {c: v[i] for c, v in comps.items()}))
    for r in rows.values():
        r.sort(key=lambda x: x[0])
    return rows, static, reader


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_session(port: int) -> zenoh.Session:
    """A Zenoh peer connected to ``tcp/127.0.0.1:<port>``, listening nowhere, no multicast."""
    return zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))


def wait_until(cond: Callable[[], Any], timeout_s: float, interval_s: float = 0.02) -> Any:
    """Poll ``cond`` until it returns something truthy (returned) or the timeout (None)."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() >= deadline:
            return None
        time.sleep(interval_s)


def query_json(session: zenoh.Session, selector: str, payload: bytes | str | None = None,
               timeout_s: float = 3.0) -> list[dict[str, Any]]:
    """``get`` with retries for Zenoh's ~0.2 s route discovery; the JSON of each reply.

    Retries only while there is no reply at all (never re-sends a command that was answered).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        kwargs: dict[str, Any] = {"timeout": 1.0, "consolidation": zenoh.ConsolidationMode.NONE}
        if payload is not None:
            kwargs["payload"] = payload.encode() if isinstance(payload, str) else payload
        replies = []
        for r in session.get(selector, **kwargs):
            src = r.ok if r.ok is not None else r.err
            replies.append(json.loads(src.payload.to_bytes()))
        if replies or time.monotonic() >= deadline:
            return replies
        time.sleep(0.1)


def daemon_config_text(port: int, state_dir: str, devices: list[dict[str, Any]], *, commands: bool = False,
                       extra: str = "") -> str:
    """A small TOML config for tests: Zenoh on ``127.0.0.1:<port>``, the given devices."""
    lines = [
        f'state_dir = "{state_dir}"',
        'log_level = "warning"',
        "",
        "[zenoh]",
        'mode = "peer"',
        f'listen = ["tcp/127.0.0.1:{port}"]',
        "scouting = false",
        "",
        "[commands]",
        f"enabled = {'true' if commands else 'false'}",
    ]
    for d in devices:
        lines += ["", "[[devices]]"]
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        for k, v in d.items():
            if not isinstance(v, dict):
                lines.append(f"{k} = {json.dumps(v)}")
        for k, v in subs.items():
            lines += [f"[devices.{k}]"] + [f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n" + extra


@contextlib.contextmanager
def running_daemon(cfg: Any) -> Iterator[Any]:
    """A :class:`service.daemon.Daemon` of ``cfg`` started and running in a thread; stopped
    and shut down on exit."""
    import threading

    from service.daemon import Daemon

    d = Daemon(cfg)
    d.start()
    t = threading.Thread(target=d.run_until_stopped, daemon=True)
    t.start()
    try:
        yield d
    finally:
        d.request_stop("test done")
        t.join(5)
        d.shutdown()
