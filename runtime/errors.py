"""Typed errors, one per phase: configuration, payloads on the bus, drivers, solvers."""

from __future__ import annotations


class RuntimeErrorBase(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(RuntimeErrorBase):
    """A configuration or scenario file is missing, unreadable or invalid.

    The message names the file, the field and the reason, so that an operator can fix it
    without reading code.
    """


class PayloadError(RuntimeErrorBase):
    """A message received on the bus failed validation (it is counted and dropped)."""


class DriverError(RuntimeErrorBase):
    """A hardware or protocol driver (CAN, MAVLink) failed."""


class SolveError(RuntimeErrorBase):
    """An optimisation problem could not be set up or solved."""
