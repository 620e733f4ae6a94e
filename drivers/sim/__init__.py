"""The IMU simulator with ground truth: a source of samples for the ``sim://`` device
(:mod:`drivers.sim_device`), the fake VN-100, the tests and the benchmarks.

    from drivers.sim import SimSettings, Simulator, simulate

Modules: :mod:`~drivers.sim.settings` (:class:`SimSettings`), :mod:`~drivers.sim.trajectory`
(scenarios and motion), :mod:`~drivers.sim.sensor_errors` (noise, biases, iron, scale and
misalignment, quantisation, magnetometer lag and rate), :mod:`~drivers.sim.disturbances`
(Earth and room field, magnets, vibration, taps) and :mod:`~drivers.sim.simulator`
(:class:`Simulator`, :func:`simulate`, the :class:`SimChunk` with the truth).  No clock, no
I/O, no filter.
"""

from drivers.sim.settings import SimSettings
from drivers.sim.simulator import SimChunk, Simulator, simulate
from drivers.sim.trajectory import PHASES, SCENARIOS

__all__ = ["SimSettings", "SimChunk", "Simulator", "simulate", "PHASES", "SCENARIOS"]
