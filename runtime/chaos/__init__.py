"""`ugv chaos`: malformed payloads, faults and a soak against the running virtual bench.

- `fuzz`: the seeded generator of malformed payloads (pure: bytes out, no I/O).
- `evidence`: pure checks of what the nodes published and what reached the CAN bus: did any
  malformed payload change an output (`invalid_acted_on`)?
- `bench`: the virtual bench under our control (the launcher, pids, a recorder, the CAN tap).
- `harness`: `run_fuzz`, `run_faults` on a running bench; `soak`: the long run and its report.

docs/reliability.md describes the harnesses and the figures.
"""
