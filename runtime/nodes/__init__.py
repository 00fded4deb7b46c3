"""Node programs: thin adapters around the cores, one process each (`ugv node <name>`).

Each module has `run(ctx) -> int`; `NODES` maps names to "module:function" for the lazy registry.
"""

NODES: dict[str, str] = {
    "perception": "runtime.nodes.perception:run",
    "tracker": "runtime.nodes.tracker:run",
    "controller": "runtime.nodes.controller:run",
    "can_driver": "runtime.nodes.can_driver:run",
    "mavlink": "runtime.nodes.mavlink_bridge:run",
    "world": "runtime.nodes.world:run",
    "ecu": "runtime.nodes.ecu:run",
    "drone": "runtime.nodes.drone:run",
}
