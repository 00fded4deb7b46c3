"""The ground station: watch, record, replay and report a vehicle (or a fleet) over Zenoh.

- `rates`: expected key rates (one place: the key table, refined by the deployment) and the
  sliding-window rate meter.
- `state`: the monitor's pure core: samples and liveliness events in, a snapshot dict out.
- `connect`: the ground station's zenoh session (deploy/zenoh/groundstation.json5, credentials,
  TLS trust), reopened until the router answers.
- `monitor` (`ugv monitor`), `mcapfile` + `record` (`ugv record`), `replay` (`ugv replay`),
  `report` (`ugv report`). See docs/groundstation.md.
"""
