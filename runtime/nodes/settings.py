"""The deployment file every node reads (`--config`): one TOML per deployment (sim, vehicle).

Sections are per concern; a node reads what it needs. Relative paths resolve against the file.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from runtime.config import Frozen, load
from runtime.drivers.can.bus import BusConfig
from runtime.drivers.mavlink.link import ConnectionString, OriginLatLonAlt
from runtime.launch.cpu_latency import CpuLatencyConfig
from runtime.messages import ID_FIELD_PATTERN
from runtime.perception.detector import DetectorConfig
from runtime.perception.transform import SensorExtrinsic
from runtime.safety.divergence import DivergenceParams
from runtime.safety.governor import GovernorParams

# The longest any stale-input stop may wait: at the vehicle's 2.5 m/s a 2 s timeout is 5 m driven
# blind, and a larger figure is more likely a unit slip (ms for s) than a wish.
MAX_STOP_TIMEOUT_S = 2.0


class ZenohSection(Frozen):
    config: str = Field("zenoh/node.json5", description="the nodes' zenoh JSON5 config")
    credentials: str | None = Field(
        None,
        description="file with one line `user:password` (mode 600) when the router has usrpwd auth on "
        "(docs/deploy.md); none for a router without auth (the virtual bench)",
    )


class SimSection(Frozen):
    scenario: str = Field("scenarios/paper.toml", description="the world's scenario")
    # Bounded here, so that a negative seed fails at load naming sim.seed (numpy's generator
    # refused it only in the world node, at run time: "expected non-negative integer").
    seed: int = Field(1, ge=0, description="the run's seed (same meaning as in `ugv bench paper`)")
    epoch_wait_s: float = Field(
        45.0,
        gt=0,
        description="how long sim processes wait for the world's epoch; above start_timeout_s + 1 s, for"
        " the world waits that long for the vehicle's nodes before it sets one",
    )
    state_rate_hz: float = Field(100.0, gt=0, description="ECU -> world vehicle-state rate")
    sensor: Literal["detections", "points"] = Field(
        "detections", description="the world's lidar output: 3-D detections, or point clouds (sensor/points)"
    )
    start_when_up: tuple[str, ...] = Field(
        ("perception", "tracker", "controller", "can_driver", "ecu"),
        description="the world sets t = 0 once these nodes' liveliness tokens are up (a node's start-up:"
        " imports, compiled kernels, solver set-up, takes 1-3 s), then 1 s later; empty: at once",
    )
    start_timeout_s: float = Field(
        30.0, gt=0, description="longest wait for `start_when_up`; then the world starts anyway and warns"
    )
    allow_calibration_mismatch: bool = Field(
        False,
        description="a calibration-error experiment: `[perception]` (mount, extrinsic, ground_z_m,"
        " min_score) may differ from the lidar the world simulates (the scenario's); the preflight warns"
        " and the world logs each difference at its start, where they otherwise refuse it"
        " (runtime/nodes/sim_calibration.py)",
    )

    @model_validator(mode="after")
    def _waits_nest(self) -> SimSection:
        if self.epoch_wait_s <= self.start_timeout_s + 1.0:
            raise ValueError(
                f"epoch_wait_s ({self.epoch_wait_s:g}) must exceed start_timeout_s + 1 s"
                f" ({self.start_timeout_s + 1.0:g}): the drone would give up before the world starts"
            )
        return self


class CanSection(Frozen):
    bus: BusConfig = Field(
        default_factory=lambda: BusConfig(interface="socketcan", channel="can0"),
        description="python-can bus: socketcan can0 on a vehicle, the simulated socketcand bus in sim",
    )
    dbc: str = Field("can/ugv.dbc", description="the frames' DBC file")
    command_timeout_s: float = Field(
        0.2, gt=0, le=MAX_STOP_TIMEOUT_S, description="ECU: stop when valid commands stop this long"
    )
    status_rate_hz: float = Field(50.0, gt=0, description="ECU status frame rate")


class PerceptionSection(Frozen):
    """The turntable on the body (^B P_T, ^B theta_T): a calibration of the vehicle."""

    mount_x: float = Field(0.30, description="^B x_T, m")
    mount_y: float = Field(0.0, description="^B y_T, m")
    mount_yaw_deg: float = Field(0.0, description="^B theta_T, deg (0 in the paper)")
    min_score: float = Field(0.3, ge=0, le=1, description="3-D detections below this score are ignored")
    detector: DetectorConfig = Field(default_factory=DetectorConfig, description="cloud detector, gating")
    extrinsic: SensorExtrinsic = Field(default_factory=SensorExtrinsic, description="lidar on the turntable")
    ros_topic: str | None = Field(
        None,
        description="zenoh key of a ROS 2 PointCloud2 topic (zenoh-bridge-ros2dds), e.g. 'points'; None: off",
    )
    estimate_max_age_s: float = Field(
        1.0, gt=0, description="gate on target/estimate only while it is younger than this"
    )
    # A frame arrives within milliseconds (load spikes: 0.3-0.5 s). One much older says the
    # sensor's clock and this computer's disagree (a clock stepped on one side): dropped here and
    # counted as stale, where the vehicle's stop would otherwise be the controller's only word.
    sensor_max_age_s: float | None = Field(
        2.0,
        gt=0,
        description="a lidar frame (detections or cloud) older than this on arrival is dropped as stale, s;"
        " None: no limit (a replay that keeps its recorded stamps)",
    )

    @field_validator("ros_topic")
    @classmethod
    def _one_topic(cls, v: str | None) -> str | None:
        # A wildcard would feed every matching sample on the bus into the detector's one-slot
        # mailbox, evicting the real clouds; an empty chunk is not a key expression.
        if v is not None and (not v or any(c in v for c in "*$?#") or "" in v.split("/")):
            raise ValueError(f"{v!r}: one topic's zenoh key (chunks separated by '/', no wildcards)")
        return v


class MavlinkSection(Frozen):
    # The same checked types as MavlinkParams (runtime/drivers/mavlink/link.py), so that a bad
    # connection or origin fails here, naming the file and the field, not in the bridge's run().
    connection: ConnectionString = Field("udpin:127.0.0.1:14550", description="pymavlink connection string")
    system_id: int = Field(1, ge=1, le=255, description="the drone's MAVLink system id")
    origin: OriginLatLonAlt = Field(
        (47.397742, 8.545594, 488.0), description="lat, lon, alt of the local frame's origin"
    )
    rate_hz: float = Field(10.0, gt=0, description="sim emulator: position message rate")


# The hot-path nodes that rehearse by default (runtime/nodes/rehearsal.py): on two cores only the
# controller's pays (docs/latency.md, "Rehearsal"); a computer with more cores can add the others.
REHEARSING_NODES = ("controller",)


class ControlSection(Frozen):
    pipeline: str = Field("mpc", description="the tracker file's pipeline (estimator, predictor, controller)")
    pose_rate_hz: float = Field(50.0, gt=0, description="vehicle/pose rate (the world, in sim)")
    prediction_timeout_s: float = Field(
        0.5, gt=0, le=MAX_STOP_TIMEOUT_S, description="older prediction: command a stop"
    )
    pose_timeout_s: float = Field(0.3, gt=0, le=MAX_STOP_TIMEOUT_S, description="older pose: command a stop")
    command_timeout_s: float = Field(
        0.25, gt=0, le=MAX_STOP_TIMEOUT_S, description="CAN driver: older command -> send stop"
    )
    tick_schedule: Literal["phase_locked", "fixed"] = Field(
        "phase_locked",
        description="controller ticks: on each prediction's arrival + follow-ups (20 Hz on average), "
        "or a fixed clock (docs/latency.md)",
    )
    coast_after_periods: float = Field(
        2.0, ge=1.0, le=4.0, description="phase_locked: tick on old data after this many periods without one"
    )
    follow_lead_ms: float = Field(
        3.0,
        ge=0.0,
        le=12.5,
        description="phase_locked: follow-up ticks start this early, so their frames carry a detection "
        "about one period old",
    )
    rehearse: tuple[Literal["tracker", "controller", "can_driver"], ...] = Field(
        REHEARSING_NODES,
        description="hot-path nodes that rehearse their step on a twin when their input is on its way "
        "(the lidar frame for the tracker and the controller, the prediction for the CAN driver), so "
        'that the real step runs with warm caches (docs/latency.md, "Rehearsal"); on two cores only '
        "the controller's pays; empty: none",
    )
    rehearsal_priority: int = Field(
        9,
        ge=2,
        le=98,
        description="SCHED_FIFO priority of the rehearsals when their node is real-time, below the node's "
        "own (10 in the launch files): only the hot path preempts them; the controller's is one lower "
        "when the tracker rehearses too",
    )


class SafetySection(Frozen):
    """Degradation: the controller's speed governor and the tracker's divergence detector."""

    governor: GovernorParams = Field(default_factory=GovernorParams)
    divergence: DivergenceParams = Field(default_factory=DivergenceParams)


class Deployment(Frozen):
    vehicle_id: str = Field("ugv1", pattern=ID_FIELD_PATTERN)  # one key chunk
    tracker: str = Field("tracker.toml", description="the tracker file (algorithms, tuning)")
    zenoh: ZenohSection = Field(default_factory=ZenohSection)
    sim: SimSection = Field(default_factory=SimSection)
    can: CanSection = Field(default_factory=CanSection)
    mavlink: MavlinkSection = Field(default_factory=MavlinkSection)
    perception: PerceptionSection = Field(default_factory=PerceptionSection)
    control: ControlSection = Field(default_factory=ControlSection)
    safety: SafetySection = Field(default_factory=SafetySection)
    cpu_latency: CpuLatencyConfig = Field(
        default_factory=CpuLatencyConfig,
        description="the CPU latency QoS request the perception bridge holds, keeping idle CPUs out of deep "
        'idle states (runtime/launch/cpu_latency.py; docs/latency.md "CPU idle states")',
    )
    source_dir: str = "."

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else Path(self.source_dir) / p


def load_deployment(path: str | Path) -> Deployment:
    path = Path(path)
    return load(Deployment, path, {"source_dir": str(path.resolve().parent)})


@dataclass
class NodeContext:
    """What `ugv node` hands a node program."""

    name: str
    deployment: Deployment
    vehicle_id: str
    connect: list[str]
    stop: threading.Event
    realtime_priority: int | None = None  # SCHED_FIFO once the session is open (the hot path)
    # A warm spare of a node that keeps its state warm in the shadow of the active process (the
    # tracker: its filter and history): the node calls it once subscribed, unannounced and not
    # publishing; it blocks until promoted (True) or told to stop (False). None: not a spare.
    await_promotion: Callable[[], bool] | None = None

    def open_session(self):
        """The node's zenoh session (with the deployment's credentials, if any). Nodes open it
        after their start-up (imports, solver set-up), so this is where a hot-path node turns
        real-time (runtime/launch/priority.py)."""
        from runtime.bus.auth import apply_auth
        from runtime.bus.session import load_config, open_loaded

        z = self.deployment.zenoh
        path = self.deployment.resolve(z.config)
        cfg = load_config(path, connect=self.connect or None)
        if z.credentials is not None:
            apply_auth(cfg, credentials=self.deployment.resolve(z.credentials), source=str(path))
        session = open_loaded(cfg, str(path))
        if self.await_promotion is None:  # a shadow spare stays below the hot path until promoted
            self.go_realtime()
        return session

    def go_realtime(self) -> None:
        """SCHED_FIFO for every thread of the process, if the launcher asked for it."""
        if self.realtime_priority is not None:
            from runtime.launch.priority import make_realtime

            make_realtime(self.realtime_priority, f"node {self.name}")


def mount_of(p: PerceptionSection):
    import math

    from runtime.geometry import TurntableMount

    return TurntableMount(p.mount_x, p.mount_y, math.radians(p.mount_yaw_deg))
