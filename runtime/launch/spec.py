"""The launch file: which processes make up a deployment, and how each is supervised.

A TOML file validated by pydantic. Each `[[process]]` is either a runtime node (`node = "estimator"`,
run as `python -m runtime.cli node estimator --config <config>`) or a raw `command`. The router, when
present, is started first and the others only once it accepts connections.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from runtime.config import Frozen, load
from runtime.messages import ID_FIELD_PATTERN
from runtime.nodes import NODES

# SCHED_FIFO priority for a process once it is up (the hot path; a raw command from exec); needs
# CAP_SYS_NICE, else a warning and the default scheduler (runtime/launch/priority.py).
RealtimePriority = Annotated[
    int | None,
    Field(
        ge=1,
        le=99,
        description="SCHED_FIFO at this priority once up (the hot path; a raw command from exec); needs "
        "CAP_SYS_NICE, else a warning and the default scheduler",
    ),
]


class RouterSpec(Frozen):
    listen: str = Field("tcp/127.0.0.1:7447", description="the router's endpoint (loopback by default)")
    config: str | None = Field(None, description="zenoh JSON5 config for the router, relative to this file")
    realtime_priority: RealtimePriority = None
    extra_listen: list[str] = Field(
        default_factory=list,
        description="more endpoints beside `listen`, e.g. the ground station's tls/<vehicle-ip>:7448",
    )


# Nodes whose warm spare runs in the shadow of the active process (subscribed, unannounced, not
# publishing) instead of waiting before its start: their state takes long to rebuild. The
# tracker's forecasts are withheld until ATP has N_L estimates (~1 s), longer than the
# controller's prediction timeout, so a tracker started fresh stops the vehicle.
# The launch's preflight reads it too: such a spare listens on the node's ports beside it.
SHADOW_NODES = frozenset({"tracker"})


class ProcessSpec(Frozen):
    name: str = Field(
        pattern=r"^[A-Za-z0-9_.-]+$",
        description='prefix of its log lines and log file; unique, and not "router" beside a [router]',
    )
    node: str | None = Field(None, description="a runtime node: `ugv node <node>`")
    command: list[str] | None = Field(None, description="or a raw command; {python} is this interpreter")
    config: str | None = Field(None, description="the node's config file, relative to this file")
    args: list[str] = Field(default_factory=list, description="extra arguments")
    env: dict[str, str] = Field(default_factory=dict, description="extra environment variables")
    restart: Literal["on-failure", "always", "never"] = Field("on-failure")
    max_restarts: int = Field(5, ge=0, description="restarts allowed within `restart_window_s`")
    restart_window_s: float = Field(60.0, gt=0)
    backoff_s: float = Field(0.2, gt=0, description="first restart delay; doubles up to backoff_max_s")
    backoff_max_s: float = Field(5.0, gt=0)
    required: bool = Field(True, description="if it keeps failing, the launcher stops everything and exits 1")
    stop_timeout_s: float = Field(3.0, gt=0, description="SIGTERM, then SIGKILL after this")
    stop_last: bool = Field(
        False,
        description="on shutdown, SIGTERM it only once every other process has exited (the router still "
        "after it): a bus the others write to while they stop, like the simulated CAN bus",
    )
    standby: bool = Field(
        False,
        description="keep a warm spare (a node process with its imports done, waiting) that takes over "
        "at once when the process dies; nodes only",
    )
    realtime_priority: RealtimePriority = None

    @model_validator(mode="after")
    def _one_of(self) -> ProcessSpec:
        if (self.node is None) == (self.command is None):
            raise ValueError("give exactly one of `node` or `command`")
        if self.standby and self.node is None:
            raise ValueError("`standby` needs a `node` process (a raw command cannot wait to be promoted)")
        if self.node is not None and self.node not in NODES:
            # Else a typo ran `ugv node trackr` six times over 14 s before "keeps failing"
            raise ValueError(f"unknown node {self.node!r}; known: {', '.join(sorted(NODES))}")
        return self

    @model_validator(mode="after")
    def _backoff_grows(self) -> ProcessSpec:
        # A cap below the first delay made every delay the cap: backoff_s 10 over backoff_max_s
        # 0.01 restarted a failing process 39 times in 5 s
        if self.backoff_max_s < self.backoff_s:
            raise ValueError(
                f"backoff_max_s ({self.backoff_max_s:g}) is below backoff_s ({self.backoff_s:g})"
            )
        return self


# The name the launcher gives the [router] it starts (log prefix, `Supervisor.pids`).
ROUTER_NAME = "router"


class LaunchSpec(Frozen):
    name: str = "launch"
    vehicle_id: str = Field("ugv1", pattern=ID_FIELD_PATTERN)  # one key chunk
    log_dir: str | None = Field(None, description="where per-process logs go (default: none)")
    router: RouterSpec | None = None
    process: list[ProcessSpec] = Field(default_factory=list)
    source_dir: str = "."

    @model_validator(mode="after")
    def _unique(self) -> LaunchSpec:
        names = [p.name for p in self.process]
        dupes = {n for n in names if names.count(n) > 1}
        if dupes:
            raise ValueError(f"duplicate process names: {sorted(dupes)}")
        if self.router is not None and ROUTER_NAME in names:
            # The launcher's own router runs under this name: its logs, its pid and its stop wave.
            raise ValueError(f"process name {ROUTER_NAME!r} is the [router]'s: rename the process")
        return self

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else Path(self.source_dir) / p


def load_launch(path: str | Path) -> LaunchSpec:
    path = Path(path)
    return load(LaunchSpec, path, {"source_dir": str(path.resolve().parent)})
