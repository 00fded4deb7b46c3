"""Diagnostics beside the contract keys: small JSON documents on ugv/<id>/diag/<node>/<what>.

Not validated payloads: they carry counters and latency records for the ground station and the
demo's summary, and nothing on the vehicle acts on them.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

from runtime.messages import diag_key

log = logging.getLogger(__name__)


def put(session: Any, vehicle_id: str, node: str, what: str, doc: dict[str, Any]) -> None:
    session.put(diag_key(vehicle_id, node, what), json.dumps(doc))


def start_drop_reporter(stop: threading.Event, period_s: float = 1.0) -> threading.Thread:
    """Every `period_s`, put each running node's `drop_report()` on its `drops_key`
    (ugv/<id>/diag/<node>/drops, the key its queryable answers on); a daemon thread, ended by `stop`.

    The ground station's feed (`ugv monitor`, `ugv record`): it may only subscribe, and keeps the
    last document when the vehicle goes. The same document also answers queries on the same key,
    from the node itself, for `ugv chaos`'s exact counts (runtime/bus/node.py has the decision).
    """
    from runtime.bus.node import running_nodes

    def loop() -> None:
        while not stop.wait(period_s):
            for node in running_nodes():
                try:
                    node.session.put(node.drops_key, json.dumps(node.drop_report()))
                except Exception as exc:  # a closing session: the next round, or none, will do
                    log.debug("drop report of %s skipped: %s", node.name, exc)

    th = threading.Thread(target=loop, name="drop-reporter", daemon=True)
    th.start()
    return th
