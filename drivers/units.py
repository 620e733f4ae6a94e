"""Unit conversions the drivers share (one definition each)."""

from __future__ import annotations

__all__ = ["GAUSS_TO_UT"]

GAUSS_TO_UT = 100.0  # uT per Gauss (VectorNav magnetometer fields and registers are in Gauss)
