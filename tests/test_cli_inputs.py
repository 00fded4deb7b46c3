"""Bad command-line input: argparse's one line (exit 2) or the CLI's one-line errors, never a
traceback, and never after a bench, a node or a certificate has started (helper-64's audit)."""

from __future__ import annotations

import argparse
import json
import re
import threading

import pytest

from runtime.cli import build_parser, main


def _refused(argv: list[str], capsys) -> str:
    """argparse's error for `argv` (exit 2), as printed."""
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize(
    "argv, option, why",
    [
        # each ran and failed later: in the worker pool (max_workers), on an empty concatenate, ...
        (["bench", "paper", "--seeds", "0", "--out", "OUT"], "--seeds", "must be a finite number above 0"),
        (["bench", "paper", "--seeds", "-1", "--out", "OUT"], "--seeds", "must be a finite number above 0"),
        (["bench", "perception", "--seeds", "0", "--out", "OUT"], "--seeds", "above 0"),
        (["bench", "ticks", "--seeds", "0"], "--seeds", "above 0"),
        (["bench", "rejoin", "--seeds", "0"], "--seeds", "above 0"),
        (["bench", "closed-loop", "--seeds", "0"], "--seeds", "above 0"),
        (["bench", "closed-loop", "--first-seed", "-1"], "--first-seed", "of 0 or more"),
        (["bench", "closed-loop", "--sensor", "radar"], "--sensor", "invalid choice"),
        (["bench", "tune", "--seeds", "0", "--only", "ekf"], "--seeds", "above 0"),
        (["bench", "tune", "--top", "0"], "--top", "above 0"),
        (["bench", "mpc", "--steps", "0"], "--steps", "above 0"),
        (["bench", "predictors", "--calls", "0"], "--calls", "above 0"),
        (["bench", "predictors", "--calls", "1.5"], "--calls", "'1.5' is not an integer"),
        # the demo ran 3-6 s with nan figures and exit 0; inf never ended
        (["demo", "--duration", "0"], "--duration", "above 0"),
        (["demo", "--duration", "-1"], "--duration", "above 0"),
        (["demo", "--duration", "nan"], "--duration", "above 0"),
        (["demo", "--duration", "inf"], "--duration", "above 0"),
        (["demo", "--seed", "-1"], "--seed", "must be a finite number of 0 or more"),
        (["bench", "latency", "--duration", "0"], "--duration", "above 0"),
        # the ground station's numbers
        (["monitor", "--once", "--window", "-1"], "--window", "above 0"),
        (["monitor", "--once", "--window", "nan"], "--window", "above 0"),
        (["monitor", "--tolerance", "-1"], "--tolerance", "of 0 or more"),
        (["monitor", "--once", "--timeout", "-1"], "--timeout", "of 0 or more"),
        (["record", "x.mcap", "--duration", "0"], "--duration", "above 0"),
        (["replay", "x.mcap", "--speed", "0"], "--speed", "above 0"),
        (["replay", "x.mcap", "--speed", "-1"], "--speed", "above 0"),
        (["replay", "x.mcap", "--speed", "nan"], "--speed", "above 0"),
        # a certificate with no name, or one expired when written (exit 0)
        (["secrets", "OUT", "--host", ""], "--host", "neither an IP address nor a DNS name"),
        (["secrets", "OUT", "--host", "my router"], "--host", "neither an IP address nor a DNS name"),
        (["secrets", "OUT", "--host", "127.0.0.1", "--days", "0"], "--days", "within 1..36500"),
        (["secrets", "OUT", "--host", "127.0.0.1", "--days", "-5"], "--days", "within 1..36500"),
        # checked by the node once up: a crash loop under the launcher
        (["node", "tracker", "--config", "c.toml", "--realtime", "1000"], "--realtime", "1..99"),
        (["node", "tracker", "--config", "c.toml", "--realtime", "-3"], "--realtime", "1..99"),
        (["node", "tracker", "--config", "c.toml", "--realtime", "0"], "--realtime", "1..99"),
    ],
)
def test_numbers_are_refused_at_parsing(argv, option, why, tmp_path, capsys):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    line = _refused(argv, capsys)
    assert f"error: argument {option}: " in line and why in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["demo", "--out", "FILE"],
        ["bench", "paper", "--out", "FILE"],
        ["bench", "perception", "--out", "FILE/sub"],
        ["bench", "latency", "--out", "FILE"],
        ["chaos", "soak", "--out", "FILE"],
        ["secrets", "FILE", "--host", "127.0.0.1"],
    ],
)
def test_an_output_directory_that_is_a_file_is_refused_at_parsing(argv, tmp_path, capsys):
    # FileExistsError (a traceback) once the run had set up
    afile = tmp_path / "afile"
    afile.write_text("not a directory\n")
    line = _refused([a.replace("FILE", str(afile)) for a in argv], capsys)
    assert "error: argument" in line and "not a directory" in line
    assert afile.read_text() == "not a directory\n"


@pytest.mark.parametrize("argv", [["bench", "ticks", "--json", "DIR"], ["bench", "rejoin", "--json", "DIR"]])
def test_a_json_file_that_is_a_directory_is_refused_at_parsing(argv, tmp_path, capsys):
    # IsADirectoryError after the whole run
    line = _refused([str(tmp_path) if a == "DIR" else a for a in argv], capsys)
    assert "error: argument --json" in line and "is a directory" in line


def test_rehearse_takes_the_deployments_node_names_or_none(capsys):
    # a wrong name failed after 6 s of the bench, naming the generated file's control.rehearse.0
    line = _refused(["bench", "latency", "--rehearse", "tracker,nope"], capsys)
    assert "argument --rehearse" in line and "nope" in line
    assert "nodes: tracker, controller, can_driver; or 'none'" in line
    assert "none" in _refused(["bench", "latency", "--rehearse", ","], capsys)
    parse = build_parser().parse_args
    both = parse(["bench", "latency", "--rehearse", "tracker,controller"])
    assert both.rehearse == ("tracker", "controller")
    assert parse(["bench", "latency", "--rehearse", "none"]).rehearse == ()
    assert parse(["bench", "latency"]).rehearse is None  # the deployment's


def test_rejoin_starts_are_the_benchs_and_the_error_names_them(capsys):
    from runtime.bench.rejoin import STARTS

    line = _refused(["bench", "rejoin", "--starts", "beside", "nowhere"], capsys)  # KeyError, a traceback
    assert "argument --starts: 'nowhere' is not a start" in line and ", ".join(STARTS) in line
    assert build_parser().parse_args(["bench", "rejoin", "--starts", "ahead"]).starts == ["ahead"]


def test_accepted_edges_still_parse(tmp_path):
    parse = build_parser().parse_args
    assert parse(["node", "tracker", "--config", "c.toml", "--realtime", "99"]).realtime == 99
    assert parse(["demo", "--seed", "0", "--out", str(tmp_path / "new" / "dir")]).seed == 0
    assert parse(["monitor", "--once", "--timeout", "0"]).timeout == 0.0  # one attempt
    assert parse(["monitor", "--tolerance", "0"]).tolerance == 0.0
    with pytest.raises(SystemExit):  # and what the old parser took
        parse(["node", "tracker", "--config", "c.toml", "--realtime", "100"])


def test_rejoin_pipelines_are_checked_against_the_tracker_file_before_any_run(capsys):
    # KeyError from the first closed loop (runtime/bench/tracking.py), a traceback
    assert main(["bench", "rejoin", "--seeds", "1", "--pipelines", "mpc", "nope"]) == 2
    err = capsys.readouterr().err
    assert "--pipelines nope: not in" in err and "(pipelines: mpc, pp" in err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    "family, grids",
    [
        ("estimator", "estimator grids: mean_filter, ekf"),
        ("predictor", "predictor grids: atp"),
        ("controller", "controller grids: pp, mpc, cascade"),
    ],
)
def test_tune_only_names_a_method_with_a_grid(family, grids, capsys):
    # KeyError from the grid (estimator, and the controllers' progress bar), after the estimation
    # runs for the predictors
    assert main(["bench", "tune", "--family", family, "--seeds", "1", "--only", "nope"]) == 2
    err = capsys.readouterr().err
    assert f"no tuning grid for nope ({grids}" in err
    assert not re.search(r"\d+/\d+", err)  # refused before any progress bar drew ("tuning 0/1")


def test_bench_mpc_refuses_zero_steps():
    from runtime.controller.timing import bench_mpc

    with pytest.raises(ValueError, match="n_steps must be at least 1"):  # IndexError in piqp's pass
        bench_mpc(0, with_cvxpy=False)


def test_node_without_a_router_is_one_line_naming_the_endpoint_and_the_fix(repo, monkeypatch, capsys):
    from runtime.bus.session import BusError

    def no_router(ctx):
        raise BusError(
            f"{ctx.deployment.zenoh.config}: zenoh could not open the session: Unable to connect to any of"
            " [Single(tcp/127.0.0.1:9)]. Timeout! at /root/.cargo/zenoh/src/net/runtime/orchestrator.rs:388."
        )

    # the node's run, as it fails when no router answers
    monkeypatch.setattr("runtime.registry.resolve", lambda family, table, name: no_router)
    monkeypatch.setattr("runtime.nodes.diag.start_drop_reporter", lambda stop: None)
    config = str(repo / "deploy" / "config" / "sim.toml")
    assert main(["node", "tracker", "--config", config, "--connect", "tcp/127.0.0.1:9"]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("ugv node tracker: ") and "Timeout!;" in line and ".rs:" not in line
    assert "the router at tcp/127.0.0.1:9 must be up first" in line and "--connect EP" in line


def test_secrets_refuses_a_bad_host_or_validity_before_writing(tmp_path):
    from runtime.groundstation.pki import check_host, make_secrets

    for host in ("127.0.0.1", "::1", "localhost", "router-1.fleet.example", "router.example."):
        assert check_host(host) == host
    for host in ("", " ", "my router", "-x.example", "a..b", "x" * 64 + ".example", "ugv_1"):
        with pytest.raises(ValueError, match="neither an IP address nor a DNS name"):
            check_host(host)
    with pytest.raises(ValueError, match="neither an IP address"):  # the CN's "length must be >= 1"
        make_secrets(tmp_path / "a", ("",))
    with pytest.raises(ValueError, match=r"days must be within 1\.\.36500"):  # 0: expired when written
        make_secrets(tmp_path / "b", ("127.0.0.1",), days=0)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_secrets_for_a_dns_name_longer_than_a_common_name(tmp_path):
    from cryptography import x509

    from runtime.groundstation.pki import make_secrets

    host = ".".join(["r" * 60, "fleet" * 10, "example"])  # 128 characters: a valid DNS name
    s = make_secrets(tmp_path, (host,))  # ValueError from the common name (<= 64) before
    cert = x509.load_pem_x509_certificate(s.router_cert.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == [host]


def _record(key: str, schema: str = "ugv.VehiclePose"):
    from runtime.groundstation.mcapfile import Record

    return Record(0.0, f"ugv/ugv1/{key}", b"{}", schema)


def test_replay_checks_every_wait_for_key_before_publishing(monkeypatch):
    from runtime.groundstation import replay as rp

    records = [_record("vehicle/pose"), _record("diag/tracker/drops", "ugv.Diag")]
    records.append(_record("health/tracker", "ugv.Liveliness"))
    assert rp.unknown_wait_for(records, ["vehicle/pose", "nope/key", "health/tracker"]) == [
        "nope/key",
        "health/tracker",  # a token, not a publisher: nothing to wait for
    ]
    monkeypatch.setattr(rp, "read_records", lambda path: records)

    class NoSession:  # the check comes before any publisher is declared
        def declare_publisher(self, *a, **k):
            raise AssertionError("declared a publisher before checking wait_for")

    with pytest.raises(rp.ReplayError, match="wait for nope/key: not among the replayed keys") as exc:
        # a typo beside a right key: the replay waited for the right one only
        rp.replay(NoSession(), "x.mcap", threading.Event(), wait_for=["vehicle/pose", "nope/key"])
    assert "(vehicle/pose; and 1 diag/ keys)" in str(exc.value)


def test_replay_error_is_one_line_exit_1(capsys):
    from runtime.groundstation.cli import _bus_errors
    from runtime.groundstation.replay import ReplayError

    def fails(args):
        raise ReplayError("x.mcap: wait for nope/key: not among the replayed keys (vehicle/pose)")

    assert _bus_errors(fails)(argparse.Namespace(command="replay")) == 1
    assert capsys.readouterr().err == (
        "ugv replay: x.mcap: wait for nope/key: not among the replayed keys (vehicle/pose)\n"
    )


def _empty_snapshot(vehicle: str) -> dict:
    from runtime.groundstation.state import GroundState

    return GroundState(vehicle).snapshot(0.0)


@pytest.mark.parametrize(
    "on_bus, hint", [(("ugv1", "ugv2"), "vehicles on the bus: ugv1, ugv2"), ((), "no vehicle on the bus")]
)
def test_monitor_once_of_a_silent_vehicle_says_who_is_there_and_exits_1(on_bus, hint, monkeypatch, capsys):
    # an empty snapshot, exit 0 and no hint before
    from runtime.groundstation import monitor

    def silent(link, state, *, window_s, connect_timeout_s):
        return monitor.OneShot(_empty_snapshot(state.vehicle), on_bus)

    monkeypatch.setattr(monitor, "snapshot_once", silent)
    assert main(["monitor", "--once", "--json", "--vehicle", "ugv9", "--window", "1"]) == 1
    out, err = capsys.readouterr()
    assert json.loads(out)["vehicle"] == "ugv9"  # the snapshot all the same: its shape is a contract
    assert err == f"ugv monitor: nothing from vehicle ugv9 within 1 s; {hint}\n"


def test_monitor_heard_is_a_token_or_a_sample():
    from runtime.groundstation.monitor import heard
    from runtime.groundstation.state import GroundState

    state = GroundState("ugv1")
    assert not heard(state.snapshot(0.0))
    state.on_liveliness("ugv/ugv1/health/tracker", True, 0.0)
    assert heard(state.snapshot(0.0))


def test_vehicles_on_bus_lists_the_health_tokens_vehicles():
    import time

    from runtime.bus import open_router
    from runtime.bus.session import loopback_config, open_session
    from runtime.demo import free_port
    from runtime.groundstation.monitor import vehicles_on_bus

    ep = f"tcp/127.0.0.1:{free_port()}"
    client = loopback_config("client", connect=[ep])
    with open_router(ep), open_session(client) as nodes, open_session(client) as ground:
        tokens = [nodes.liveliness().declare_token(f"ugv/{v}/health/tracker") for v in ("ugv2", "ugv1")]
        tokens.append(nodes.liveliness().declare_token("ugv/ugv1/health/controller"))
        deadline, seen = time.monotonic() + 5.0, ()
        while seen != ("ugv1", "ugv2") and time.monotonic() < deadline:  # the tokens reach the router
            seen = vehicles_on_bus(ground)
        assert seen == ("ugv1", "ugv2")
        for t in tokens:
            t.undeclare()


@pytest.mark.parametrize("prio", ["0", "100", "-3", "x"])
def test_the_routers_realtime_priority_is_refused_at_parsing(
    prio: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from runtime.bus import router

    with pytest.raises(SystemExit) as exc:
        router.main(["--realtime", prio])
    assert exc.value.code == 2
    assert "--realtime" in capsys.readouterr().err
