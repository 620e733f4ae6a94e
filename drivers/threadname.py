"""The operating system's name of the calling thread, from its Python name.

Python 3.11 names threads only for itself: ``top -H``, ``ps -L`` and ``/proc/PID/task/TID/comm``
show every thread of the daemon as ``python``, so one cannot tell a busy device thread from
a busy publisher or Zenoh's own threads. :func:`name_os_thread` gives the calling thread
its Python name (the first 15 bytes: the kernel's limit) with ``prctl(PR_SET_NAME)``, on
Linux; elsewhere, or if libc cannot be loaded, it does nothing (a name is a diagnostic,
never a reason to fail). Called first thing in each of the daemon's and the drivers'
thread bodies; ``tests/bench/bench_cpu.py`` reads the names to split the CPU time by
thread.
"""

from __future__ import annotations

import sys
import threading

_PR_SET_NAME = 15
_MAX_BYTES = 15  # TASK_COMM_LEN (16) with its NUL
_prctl = None  # the libc function, once loaded; False: not available


def os_thread_name(name: str) -> bytes:
    """The bytes the kernel keeps of ``name``: UTF-8, at most 15 bytes, cut at a character."""
    raw = name.encode("utf-8", "replace")[:_MAX_BYTES]
    return raw.decode("utf-8", "ignore").encode("utf-8")


def name_os_thread(name: str | None = None) -> bool:
    """Name the calling thread (``name``, default its Python name) for the OS; True if done."""
    global _prctl
    if not sys.platform.startswith("linux") or _prctl is False:
        return False
    if _prctl is None:
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            f = libc.prctl
            f.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
            f.restype = ctypes.c_int
            _prctl = f
        except (OSError, AttributeError, ImportError):
            _prctl = False
            return False
    raw = os_thread_name(threading.current_thread().name if name is None else name)
    return _prctl(_PR_SET_NAME, raw, 0, 0, 0) == 0
