"""The controller interface: the vehicle's state and the predicted target trajectory in, a command out.

Controllers are pure cores: no I/O, explicit time; they may keep memory between steps (the
previous steering for the incremental MPC), which `reset()` clears. They never raise on a bad
solve: they fall back, and say so in the output's status and diagnostics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from runtime.predictor.base import Forecast


@dataclass(frozen=True)
class VehicleState:
    """The UGV at its reference point (the middle of the wheelbase) in Sigma_G."""

    t: float
    x: float
    y: float
    heading: float
    speed: float  # m/s, body x
    steer: float  # rad, front wheel angle; the rear axle steers -steer (counter-phase, Eq. 2)
    yaw_rate: float = 0.0
    lateral_speed: float = 0.0  # m/s, body y (the dynamic model's state)


@dataclass(frozen=True)
class Command:
    speed: float  # m/s setpoint
    steer: float  # rad, front wheel angle (rear = -steer)


@dataclass(frozen=True)
class ControlOutput:
    command: Command
    status: str = "ok"  # "ok" | "fallback" | "stop"
    diagnostics: dict[str, float] = field(default_factory=dict)


def steering_memory(measured: float) -> float:
    """The steering a controller without memory starts from: the measured angle, or straight
    ahead when that is not a number (a glitch must not become a NaN command)."""
    return measured if math.isfinite(measured) else 0.0


class Controller(Protocol):
    def step(self, state: VehicleState, reference: Forecast) -> ControlOutput: ...

    def reset(self) -> None: ...
