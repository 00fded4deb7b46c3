"""Diagnostics beside the contract keys: small JSON documents on ugv/<id>/diag/<node>/<what>.

Not validated payloads: they carry counters and latency records for the ground station and the
demo's summary, and nothing on the vehicle acts on them.
"""

from __future__ import annotations

import json
from typing import Any


def diag_key(vehicle_id: str, node: str, what: str) -> str:
    return f"ugv/{vehicle_id}/diag/{node}/{what}"


def put(session: Any, vehicle_id: str, node: str, what: str, doc: dict[str, Any]) -> None:
    session.put(diag_key(vehicle_id, node, what), json.dumps(doc))
