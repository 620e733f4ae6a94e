"""The IMU simulator with ground truth (a source of samples for the ``sim://`` device, the
tests and the benchmarks); see :mod:`drivers.sim.simulator`."""

from drivers.sim.simulator import PHASES, SCENARIOS, SimChunk, SimSettings, Simulator, simulate

__all__ = ["SimSettings", "SimChunk", "Simulator", "simulate", "PHASES", "SCENARIOS"]
