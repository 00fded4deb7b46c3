"""The launcher's supervisor with plain child programs: logs, restarts, failure, clean stop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from runtime.errors import ConfigError
from runtime.launch.spec import LaunchSpec, ProcessSpec, load_launch
from runtime.launch.supervisor import Supervisor
from tests.waiting import wait_for


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it is gone for our purposes.
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().split()[2] != "Z"


def spec(*procs: ProcessSpec) -> LaunchSpec:
    return LaunchSpec(name="t", process=list(procs))


def py(code: str) -> list[str]:
    return ["{python}", "-c", textwrap.dedent(code)]


def launcher(launch: Path, stderr: int = subprocess.STDOUT) -> subprocess.Popen[str]:
    """`ugv launch FILE` as a child process, its output a text pipe (stderr with it, or PIPE)."""
    return subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "launch", str(launch)],
        stdout=subprocess.PIPE,
        stderr=stderr,
        text=True,
    )


def run_in_thread(sup: Supervisor) -> tuple[threading.Thread, threading.Event, list]:
    stop, result = threading.Event(), []
    th = threading.Thread(target=lambda: result.append(sup.run(stop)), daemon=True)
    th.start()
    return th, stop, result


def test_logs_are_prefixed_and_collected(tmp_path):
    lines: list[str] = []
    sup = Supervisor(
        spec(ProcessSpec(name="hello", command=py("print('hi there')"), restart="never")),
        sink=lines.append,
        log_dir=tmp_path,
    )
    assert sup.run(threading.Event()) == 0
    assert "[hello] hi there" in lines
    assert (tmp_path / "hello.log").read_text() == "hi there\n"


def test_crashed_process_is_restarted_with_backoff():
    lines: list[str] = []
    crash = ProcessSpec(name="crashy", command=py("import sys; sys.exit(3)"), max_restarts=2, backoff_s=0.05)
    sup = Supervisor(spec(crash), sink=lines.append)
    assert sup.run(threading.Event()) == 1  # keeps failing: non-zero exit
    starts = [line for line in lines if line.startswith("[launch] started crashy")]
    assert len(starts) == 3
    assert any("keeps failing" in line for line in lines)


def test_optional_process_failing_does_not_stop_the_launch():
    crash = ProcessSpec(name="opt", command=py("raise SystemExit(1)"), max_restarts=0, required=False)
    sup = Supervisor(spec(crash), sink=lambda _: None)
    assert sup.run(threading.Event()) == 0


def test_a_required_process_that_fails_without_restarts_fails_the_launch():
    """restart = never: the launch returned 0 with the rest running on without it."""
    lines: list[str] = []
    once = ProcessSpec(name="once", command=py("raise SystemExit(3)"), restart="never")
    sleeper = ProcessSpec(name="sleeper", command=py("import time; time.sleep(30)"), restart="never")
    sup = Supervisor(spec(once, sleeper), sink=lines.append)
    assert sup.run(threading.Event()) == 1
    assert sup.failed == "once exited with 3 (restart = never)"
    assert all(c.proc is None or c.proc.poll() is not None for c in sup.children)  # the rest stopped
    ok = ProcessSpec(name="job", command=py("raise SystemExit(0)"), restart="never")
    assert Supervisor(spec(ok), sink=lambda _: None).run(threading.Event()) == 0  # a one-shot job


def test_the_router_is_restarted_whatever_its_exit_code():
    """A router stopped from outside exits 0; under on-failure it stayed down and the launch ran
    on without the bus."""
    from runtime.demo import free_port
    from runtime.launch.spec import RouterSpec

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sleeper = ProcessSpec(name="sleeper", command=py("import time; time.sleep(30)"), restart="never")
    sup = Supervisor(
        LaunchSpec(name="t", router=RouterSpec(listen=endpoint), process=[sleeper]), sink=lambda _: None
    )
    th, stop, result = run_in_thread(sup)
    try:
        assert sup.started.wait(60.0)
        first = sup.pids()["router"]
        os.kill(first, signal.SIGTERM)
        assert wait_for(lambda: sup.pids().get("router") not in (None, first), 15.0)
        assert sup.failed is None
    finally:
        stop.set()
        th.join(30.0)
    assert result == [0]


def test_stop_terminates_children_and_their_children():
    # The child spawns a grandchild and both sleep; stopping the launch must leave neither behind.
    code = """
        import subprocess, sys, time
        g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        print("grandchild", g.pid, flush=True)
        time.sleep(60)
    """
    lines: list[str] = []
    sup = Supervisor(spec(ProcessSpec(name="parent", command=py(code))), sink=lines.append)
    th, stop, result = run_in_thread(sup)
    try:
        assert wait_for(lambda: any("grandchild" in line for line in lines), 10.0)
        child_pid = sup.pids()["parent"]
        grand_pid = int(next(line for line in lines if "grandchild" in line).split()[-1])
        stop.set()
        th.join(timeout=15)
        assert result == [0]
        assert wait_for(lambda: not alive(child_pid) and not alive(grand_pid), 5)
    finally:
        stop.set()
        sup.shutdown()


def test_sigterm_ignoring_child_is_killed():
    code = """
        import signal, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        print("ready", flush=True)
        time.sleep(60)
    """
    lines: list[str] = []
    stubborn = ProcessSpec(name="stubborn", command=py(code), stop_timeout_s=0.5)
    sup = Supervisor(spec(stubborn), sink=lines.append)
    th, stop, _ = run_in_thread(sup)
    try:
        assert wait_for(lambda: any("ready" in line for line in lines), 10.0)
        pid = sup.pids()["stubborn"]
        stop.set()
        th.join(timeout=10)
        assert wait_for(lambda: not alive(pid), 3)
    finally:
        stop.set()
        sup.shutdown()


def test_launcher_process_sigterm_leaves_no_orphans(tmp_path):
    launch = tmp_path / "l.toml"
    launch.write_text(
        textwrap.dedent(
            """
            name = "orphans"
            [[process]]
            name = "sleeper"
            command = ["{python}", "-c", "import time; print('up', flush=True); time.sleep(60)"]
            """
        )
    )
    proc = launcher(launch)
    child_pid = None
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "started sleeper (pid" in line:
                child_pid = int(line.rsplit("pid", 1)[1].strip(" )\n"))
            if "[sleeper] up" in line:
                break
        assert child_pid is not None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        assert wait_for(lambda: not alive(child_pid), 5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if child_pid and alive(child_pid):
            os.kill(child_pid, signal.SIGKILL)


def test_launch_file_validation(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[process]]\nname = "x"\n')
    with pytest.raises(ConfigError, match="exactly one of"):
        load_launch(bad)
    dup = tmp_path / "dup.toml"
    dup.write_text(
        '[[process]]\nname = "x"\nnode = "tracker"\n[[process]]\nname = "x"\nnode = "controller"\n'
    )
    with pytest.raises(ConfigError, match="duplicate"):
        load_launch(dup)
    # The launcher's router takes this name (its log prefix, its pid, its stop wave after the rest).
    taken = tmp_path / "taken.toml"
    taken.write_text('[router]\n[[process]]\nname = "router"\ncommand = ["true"]\n')
    with pytest.raises(ConfigError, match=r"(?s)taken\.toml.*'router' is the \[router\]'s"):
        load_launch(taken)
    # Without a [router] the name is free.
    taken.write_text('[[process]]\nname = "router"\ncommand = ["true"]\n')
    assert [p.name for p in load_launch(taken).process] == ["router"]
    # A node name the runtime lacks: it was run and retried for 14 s before "keeps failing".
    typo = tmp_path / "typo.toml"
    typo.write_text('[[process]]\nname = "t"\nnode = "trackr"\n')
    with pytest.raises(
        ConfigError, match=r"(?s)typo\.toml.*process\.0.*unknown node 'trackr'; known: can_driver"
    ):
        load_launch(typo)
    # A backoff cap below the first delay made every delay the cap (39 restarts in 5 s).
    storm = tmp_path / "storm.toml"
    storm.write_text('[[process]]\nname = "s"\ncommand = ["false"]\nbackoff_s = 10\nbackoff_max_s = 0.01\n')
    with pytest.raises(ConfigError, match=r"backoff_max_s \(0.01\) is below backoff_s \(10\)"):
        load_launch(storm)


def _fifo_allowed() -> bool:
    """Whether this machine lets us use SCHED_FIFO (CAP_SYS_NICE), tried in a throwaway child."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def test_realtime_priority_reaches_every_thread_or_is_warned():
    """SCHED_FIFO is set before exec, so threads the program starts later inherit it."""
    code = """
        import os, threading
        seen = []
        t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
        t.start(); t.join()
        print("policy", os.sched_getscheduler(0), seen[0], os.sched_getparam(0).sched_priority, flush=True)
    """
    lines: list[str] = []
    sup = Supervisor(spec(ProcessSpec(name="rt", command=py(code), restart="never", realtime_priority=3)),
                     sink=lines.append)  # fmt: skip
    assert sup.run(threading.Event()) == 0
    out = next(line for line in lines if "policy" in line)
    warned = any("SCHED_FIFO refused" in line for line in lines)
    if _fifo_allowed():
        assert out.endswith(f"policy {os.SCHED_FIFO} {os.SCHED_FIFO} 3") and not warned
    else:
        assert out.endswith(f"policy {os.SCHED_OTHER} {os.SCHED_OTHER} 0") and warned


def test_default_processes_keep_the_default_scheduler():
    lines: list[str] = []
    code = "import os; print('policy', os.sched_getscheduler(0), flush=True)"
    sup = Supervisor(spec(ProcessSpec(name="plain", command=py(code), restart="never")), sink=lines.append)
    assert sup.run(threading.Event()) == 0
    assert any(line.endswith(f"policy {os.SCHED_OTHER}") for line in lines)


def test_make_realtime_switches_threads_that_already_run():
    """A node turns real-time once up: threads started before (zenoh's) must be switched too."""
    code = """
        import os, threading, time
        from runtime.launch.priority import make_realtime
        ready, done = threading.Event(), threading.Event()
        seen = []
        def worker():
            ready.set(); done.wait(); seen.append(os.sched_getscheduler(0))
        t = threading.Thread(target=worker); t.start(); ready.wait()
        ok = make_realtime(2, "test")
        done.set(); t.join()
        print("result", ok, os.sched_getscheduler(0), seen[0], flush=True)
    """
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    line = next(x for x in out.stdout.splitlines() if x.startswith("result"))
    if _fifo_allowed():
        assert line == f"result True {os.SCHED_FIFO} {os.SCHED_FIFO}"
    else:
        assert line == f"result False {os.SCHED_OTHER} {os.SCHED_OTHER}"
        assert "SCHED_FIFO refused" in out.stderr


def test_nodes_get_realtime_as_an_argument_not_at_exec():
    """Start-up (imports, solver set-up) must not run real-time: a node switches once up."""
    launch = LaunchSpec(
        name="t",
        router={"listen": "tcp/127.0.0.1:7447", "realtime_priority": 7},
        process=[ProcessSpec(name="tracker", node="tracker", config="x.toml", realtime_priority=9)],
    )
    sup = Supervisor(launch)
    argv = {c.spec.name: c.argv for c in sup.children}
    assert argv["tracker"][-2:] == ["--realtime", "9"]
    assert argv["router"][-2:] == ["--realtime", "7"]
    assert all(c.spec.realtime_priority is None for c in sup.children if c.spec.name == "router")


def test_stop_last_processes_outlive_the_others_stop(tmp_path):
    """A `stop_last` process (the simulated CAN bus) gets its SIGTERM only once every other process
    has exited, so their last frames still reach it; the router, if any, after that."""
    journal = tmp_path / "journal"
    code = """
        import signal, sys, time
        name, linger = sys.argv[1], float(sys.argv[2])
        def on_term(*_):
            time.sleep(linger)  # a node draining: its last frames go to the bus
            with open(sys.argv[3], "a") as f:
                f.write(f"{name} {time.monotonic()}\\n")
            sys.exit(0)
        signal.signal(signal.SIGTERM, on_term)
        print("ready", flush=True)
        time.sleep(60)
    """

    def proc(name: str, linger: float, **kw) -> ProcessSpec:
        return ProcessSpec(name=name, command=py(code), args=[name, str(linger), str(journal)], **kw)

    lines: list[str] = []
    sup = Supervisor(
        spec(proc("bus", 0.0, stop_last=True), proc("driver", 0.4), proc("ecu", 0.2)), sink=lines.append
    )
    th, stop, result = run_in_thread(sup)
    try:
        assert wait_for(lambda: sum("ready" in line for line in lines) == 3, 10.0)
        stop.set()
        th.join(timeout=15)
        assert result == [0]
        exits = dict(line.split() for line in journal.read_text().splitlines())
        assert set(exits) == {"bus", "driver", "ecu"}
        # The bus exits at once on its SIGTERM: after the slowest other process, not before.
        assert float(exits["bus"]) > float(exits["driver"]) > float(exits["ecu"])
    finally:
        stop.set()
        sup.shutdown()


def test_started_is_set_once_every_process_is_spawned():
    # A client of the launch (the demo's recorder) waits for `started`: the kernels' compile before
    # the spawns can outlast its connect timeout. Not before the spawns, and not when start fails.
    proc = ProcessSpec(name="sleeper", command=py("import time; time.sleep(30)"), restart="never")
    sup = Supervisor(spec(proc), sink=lambda _: None)
    assert not sup.started.is_set()
    th, stop, result = run_in_thread(sup)
    try:
        assert sup.started.wait(30.0)
        assert "sleeper" in sup.pids()
    finally:
        stop.set()
        th.join(30.0)
    assert result == [0]

    # A router that never listens: start fails, `started` stays clear, run returns 1 (after the
    # supervisor's wait for the router, 10 s by default).
    from runtime.demo import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    silent = Supervisor(
        spec(proc), router_endpoint=endpoint, sink=lambda _: None, router_listen_timeout_s=1.0
    )
    silent.router = silent.children[0]  # the "router" is the sleeper: it never listens there
    assert silent.run(threading.Event()) == 1
    assert not silent.started.is_set() and silent.failed == "router did not start listening"
    assert all(c.proc is None or c.proc.poll() is not None for c in silent.children)  # stopped


def test_a_router_port_already_taken_fails_the_launch_before_any_process():
    """Another launch's router held the port: ours failed to bind and was retried for ever, while
    the nodes, finding the port open, joined that other vehicle's bus (its commands too)."""
    import socket

    from runtime.launch.spec import RouterSpec

    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    try:
        endpoint = f"tcp/127.0.0.1:{holder.getsockname()[1]}"
        proc = ProcessSpec(name="sleeper", command=py("import time; time.sleep(30)"), restart="never")
        sup = Supervisor(
            LaunchSpec(name="t", router=RouterSpec(listen=endpoint), process=[proc]), sink=lambda _: None
        )
        assert sup.run(threading.Event()) == 1
        assert sup.failed is not None and "is already in use" in sup.failed
        assert all(c.proc is None and not c.starts for c in sup.children)  # nothing was started
    finally:
        holder.close()


def test_the_router_endpoint_is_read_without_zenohs_metadata_and_config() -> None:
    """The launcher waits for its router on [router].listen: an endpoint carrying zenoh's
    `?metadata` or `#config` raised on its port (int('7447#iface=lo')), a traceback out of the
    launch."""
    from runtime.launch.supervisor import endpoint_host_port

    assert endpoint_host_port("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert endpoint_host_port("tcp/[::1]:7447#iface=lo") == ("::1", 7447)
    assert endpoint_host_port("tls/127.0.0.1:7448?prio=1-7#iface=lo") == ("127.0.0.1", 7448)
