"""The virtual bench with the vehicle's secured router: what a ground station meets on a vehicle.

`secure_launch` takes the bench `ugv demo` runs (runtime.demo: free ports, the sim deployment and
launch file) and swaps its router for deploy/zenoh/vehicle-router.json5 with secrets generated
into the run's directory: loopback tcp for the nodes (which log in as `vehicle` through the
deployment's `[zenoh] credentials`), TLS on loopback for the ground station (`groundstation`,
read-only). `ugv demo --secure` runs it; the ground-station tests use it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from runtime.demo import DEPLOY, Overrides, Ports, free_port, sim_launch, write_deployment
from runtime.groundstation.connect import GroundLink
from runtime.groundstation.pki import Secrets, make_secrets, write_secured_router
from runtime.launch.spec import LaunchSpec, RouterSpec

__all__ = ["SecureBench", "secure_launch"]


@dataclass(frozen=True)
class SecureBench:
    spec: LaunchSpec
    endpoint: str  # the nodes' loopback endpoint (tcp)
    tls_endpoint: str  # the ground station's (tls)
    deployment: Path
    secrets: Secrets

    def ground_link(self) -> GroundLink:
        """The ground station's link: the shipped groundstation.json5, this run's secrets."""
        return GroundLink(
            connect=(self.tls_endpoint,), credentials=self.secrets.groundstation, tls_ca=self.secrets.ca
        )

    def vehicle_link(self) -> GroundLink:
        """A vehicle-side session (the demo's own recorder): a peer of the nodes, node.json5 with
        their credentials, so it sees the samples in the order the nodes do."""
        return GroundLink(
            config=DEPLOY / "zenoh" / "node.json5",
            connect=(self.endpoint,),
            credentials=self.secrets.vehicle,
        )


def secure_launch(
    out: Path,
    ports: Ports,
    *,
    seed: int | None = None,
    log_dir: Path | None = None,
    sensor: str | None = None,
    overrides: Overrides | None = None,
) -> SecureBench:
    """The bench's launch spec and deployment in `out`, with the secured router and fresh secrets."""
    out = Path(out).resolve()
    secrets = make_secrets(out / "secrets")
    deployment = write_deployment(out, ports, seed=seed, sensor=sensor, overrides=overrides)
    text = deployment.read_text()
    marker = "[zenoh]\n"
    if marker not in text:
        raise ValueError(f"{deployment}: no [zenoh] section to add the credentials to")
    line = f"credentials = {json.dumps(str(secrets.vehicle))}\n"
    deployment.write_text(text.replace(marker, marker + line, 1))
    spec, endpoint = sim_launch(deployment, ports, log_dir)
    tls = f"tls/127.0.0.1:{free_port()}"
    router_cfg = write_secured_router(
        DEPLOY / "zenoh" / "vehicle-router.json5", secrets, [endpoint, tls], out / "router.json5"
    )
    assert spec.router is not None
    router = RouterSpec(listen=spec.router.listen, config=str(router_cfg), extra_listen=[tls])
    return SecureBench(spec.model_copy(update={"router": router}), endpoint, tls, deployment, secrets)
