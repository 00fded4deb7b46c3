"""Safety cores beside the control pipeline: pure, no I/O, explicit float time.

- `governor.SpeedGovernor`: caps the commanded speed while the target is not seen (a lidar
  dropout), and after a longer loss (at most 2 s: its fields are bounded) brings the vehicle to a
  controlled stop; it lets speed come back (rate-limited, within the vehicle file's acceleration)
  once the target is reacquired.
- `divergence.DivergenceDetector`: tells when the estimator no longer agrees with its
  measurements (or its numbers are absurd), so the tracker node resets it.

The nodes (runtime/nodes/controller.py, runtime/nodes/tracker.py) hold one of each and call them
from small hooks; docs/reliability.md gives the figures.
"""

from runtime.safety.divergence import DivergenceDetector, DivergenceParams, Verdict
from runtime.safety.governor import GovernorParams, GovernorState, SpeedGovernor

__all__ = [
    "DivergenceDetector",
    "DivergenceParams",
    "GovernorParams",
    "GovernorState",
    "SpeedGovernor",
    "Verdict",
]
