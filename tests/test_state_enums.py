"""The states are str-valued enums: published JSON and CSV text carry the bare values."""

from __future__ import annotations

import json

import numpy as np

from ahrs.calibrator import CalibratorState, MagCalibrator
from ahrs.field import FieldSource
from ahrs.filter import AhrsFilter
from ahrs.types import FilterSettings
from service.device_worker import FilterHealth, WorkerState
from service.payloads import calibration_dict


def test_enum_values_are_the_published_strings():
    assert [s.value for s in CalibratorState] == ["collecting", "learning", "frozen"]
    assert [s.value for s in WorkerState] == ["connecting", "opened", "streaming", "stalled", "disconnected",
                                              "retrying", "failed", "ended", "stopped"]
    assert {s.value for s in FieldSource} == {"wmm", "settings", "loaded", "provisional", "learned"}
    assert "ok" in {h.value for h in FilterHealth}
    for member in (CalibratorState.FROZEN, WorkerState.STREAMING, FieldSource.WMM):
        assert member == member.value and str(member) == member.value and f"{member}" == member.value
        assert json.dumps({"s": member}) == json.dumps({"s": member.value})


def test_calibrator_state_transitions_use_the_enum():
    c = MagCalibrator()
    assert c.state is CalibratorState.COLLECTING
    c.freeze(True)
    assert c.state is CalibratorState.FROZEN
    c.freeze(False)
    assert c.state is CalibratorState.COLLECTING
    c.mark_loaded()
    assert c.state is CalibratorState.LEARNING


def test_calibration_payload_text_unchanged():
    f = AhrsFilter(FilterSettings())
    f.set_learning(False)
    f.step(0.0, np.zeros(3), np.array([0.0, 0.0, -9.81]), np.array([20.0, 0.0, 40.0]))
    est = f.calibration_estimate()
    assert est.learning is CalibratorState.FROZEN
    d = calibration_dict("imu0", est, learning_enabled=False, revision=f.calibration_revision, file="x.json",
                         last_saved_unix_s=None, bank=())
    assert '"learning": "frozen"' in json.dumps(d)
    assert f.field_reference is not None and f.field_reference.source is FieldSource.PROVISIONAL
