"""The ``ahrs-replay`` output writer: one CSV row per :class:`service.output.OutputRecord`.

Columns (:data:`OUTPUT_COLUMNS`): ``t,qw,qx,qy,qz,yaw_deg,pitch_deg,roll_deg,heading_deg,
cal_status,mag_disturbed,sigma_n_deg,sigma_e_deg,sigma_d_deg``. The attitude is the
record's, the body's (the mounting applied, as on Zenoh and in Rerun); the cells after
``t`` are empty before the filter is initialised. ``heading_deg`` is the true heading when
a location is known, else the magnetic heading; ``sigma_*_deg`` the 1-sigma attitude
uncertainty about the world's north, east and down axes. Numbers are written with 9
significant digits.
"""

from __future__ import annotations

import csv
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:  # (imported by ahrs-replay before the arguments are parsed: kept light)
    from service.output import OutputRecord

__all__ = ["OUTPUT_COLUMNS", "ReplayCsvWriter"]

OUTPUT_COLUMNS = ("t", "qw", "qx", "qy", "qz", "yaw_deg", "pitch_deg", "roll_deg", "heading_deg",
                  "cal_status", "mag_disturbed", "sigma_n_deg", "sigma_e_deg", "sigma_d_deg")


def _fmt(v: float) -> str:
    return f"{v:.9g}"


# one row as one %-format: the same text as csv.writer of the _fmt cells (numbers need no
# quoting), in one call instead of fourteen
_ROW = ",".join(["%.9g"] * 9 + ["%d", "%d"] + ["%.9g"] * 3) + "\n"
_EMPTY_TAIL = "," * (len(OUTPUT_COLUMNS) - 1) + "\n"


class ReplayCsvWriter:
    """A :class:`service.output.Sink` writing rows to an open text file (header first).

    ``close`` flushes; the file itself belongs to the caller (``ahrs-replay`` writes it
    atomically).
    """

    def __init__(self, f: TextIO):
        self._f = f
        self._write = f.write
        csv.writer(f, lineterminator="\n").writerow(OUTPUT_COLUMNS)
        self.rows = 0

    def write(self, record: OutputRecord) -> None:
        out = record.out
        self.rows += 1
        if out is None:
            self._write(_fmt(record.t_s) + _EMPTY_TAIL)
            return
        heading = record.heading_true_deg if record.heading_true_deg is not None else record.heading_mag_deg
        qw, qx, qy, qz = (float(c) for c in record.quat_wxyz)
        sn, se, sd = (float(c) for c in out.attitude_sigma_deg)
        self._write(_ROW % (record.t_s, qw, qx, qy, qz, record.yaw_deg, record.pitch_deg, record.roll_deg, heading,
                            int(out.calibration.status), int(out.mag_disturbed), sn, se, sd))

    def close(self) -> None:
        self._f.flush()
