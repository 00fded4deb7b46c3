"""The supervisor when things around it fail: its outputs, its children's children, spawns, its own stop.

Every process a test starts is ended by its pid in a `finally`, whatever the test saw.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time

import pytest

from runtime.launch.spec import ProcessSpec
from runtime.launch.supervisor import Supervisor
from tests.test_launch import alive, launcher, py, run_in_thread, spec
from tests.waiting import wait_for

# 1500 lines of ~110 bytes: more than a pipe holds (64 KiB), so a child nobody drains blocks.
NOISY = "for i in range(1500): print(f'line {i} ' + 'x' * 100, flush=True)\nprint('done', flush=True)"


def kill_pids(*pids: int | None) -> None:
    for pid in pids:
        if pid:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def end_children(sup: Supervisor) -> None:
    """SIGKILL and reap every process the supervisor started (by pid), whatever state it is in."""
    for c in sup.children:
        for proc in (c.proc, c.spare):
            if proc is not None:
                kill_pids(proc.pid)
                with contextlib.suppress(Exception):
                    subprocess.Popen.wait(proc, timeout=5)


def pid_after(lines: list[str], marker: str) -> int | None:
    for line in list(lines):
        if marker in line:
            return int(line.rsplit(marker, 1)[1].split()[0].strip("()"))
    return None


# -- 1. a child's output is drained whatever happens to its lines -------------------------------------


def test_a_full_log_file_does_not_block_the_child(tmp_path):
    (tmp_path / "noisy.log").symlink_to("/dev/full")  # every write: ENOSPC
    lines: list[str] = []
    sup = Supervisor(
        spec(ProcessSpec(name="noisy", command=py(NOISY), restart="never")),
        sink=lines.append,
        log_dir=tmp_path,
    )
    th, stop, result = run_in_thread(sup)
    try:
        th.join(timeout=10)
        assert result == [0]  # the child ran to its end: nothing blocked on a full pipe
        assert "[noisy] done" in lines
        assert sum("its log file failed" in line for line in lines) == 1  # warned once
        assert sup.lost_lines == {"noisy.log": 1501}
    finally:
        stop.set()
        th.join(timeout=10)
        end_children(sup)


def test_a_failing_output_does_not_block_the_child_nor_the_launcher(tmp_path):
    def closed_stdout(line: str) -> None:
        raise BrokenPipeError(32, "Broken pipe")

    sup = Supervisor(
        spec(ProcessSpec(name="noisy", command=py(NOISY), restart="never")),
        sink=closed_stdout,
        log_dir=tmp_path,
    )
    th, stop, result = run_in_thread(sup)
    try:
        th.join(timeout=10)
        assert result == [0]
        # The log file is written apart from the output: it has every line.
        assert (tmp_path / "noisy.log").read_text().splitlines()[-1] == "done"
        assert sup.lost_lines["output"] > 1501
    finally:
        stop.set()
        th.join(timeout=10)
        end_children(sup)


def test_launcher_output_piped_to_head_keeps_draining(tmp_path):
    """`ugv launch X | head -3`: once head is gone the launcher still drains its children."""
    done = tmp_path / "done"
    launch = tmp_path / "l.toml"
    code = f"{NOISY}\nopen({str(done)!r}, 'w').close()\nimport time; time.sleep(60)"
    launch.write_text(
        f'name = "head"\n[[process]]\nname = "noisy"\ncommand = {json.dumps(["{python}", "-c", code])}\n'
    )
    proc = launcher(launch, stderr=subprocess.PIPE)
    child_pid = None
    try:
        assert proc.stdout is not None
        head: list[str] = []
        while child_pid is None and len(head) < 3000:  # the launcher's "started" may come after line 0
            head.append(proc.stdout.readline())
            child_pid = pid_after(head, "started noisy (pid")
        proc.stdout.close()  # head exits
        assert wait_for(done.exists, 10.0)  # the child got through its 165 kB of output
        assert proc.poll() is None  # the launcher still runs, supervising
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert proc.stderr is not None
        assert "cannot write to the launcher's output" in proc.stderr.read()
        assert child_pid is not None and wait_for(lambda: not alive(child_pid), 5)
    finally:
        kill_pids(proc.pid if proc.poll() is None else None, child_pid)
        proc.wait(timeout=5)


# -- 2. no orphans -----------------------------------------------------------------------------------

WRAPPER = 'sleep 60 & echo "grandchild $!"; '


def test_an_exited_child_takes_what_it_spawned_with_it():
    # Each start leaves a sleeping grandchild behind in the child's group: each must go at the reap,
    # and the stop must not wait for the log readers their pipes kept open.
    lines: list[str] = []
    wrapper = ProcessSpec(
        name="wrapper",
        command=["sh", "-c", WRAPPER + "sleep 0.2; exit 1"],
        max_restarts=2,
        backoff_s=0.05,
        required=False,
    )
    sup = Supervisor(spec(wrapper), sink=lines.append)
    grandchildren: list[int] = []
    try:
        t0 = time.monotonic()
        assert sup.run(threading.Event()) == 0
        elapsed = time.monotonic() - t0
        grandchildren = [int(line.split()[-1]) for line in lines if line.startswith("[wrapper] grandchild")]
        assert len(grandchildren) == 3
        assert wait_for(lambda: not any(alive(pid) for pid in grandchildren), 2.0)
        # Three 0.2 s runs and their backoff take ~1 s; the stop used to wait 2 s on each log
        # reader a leaked grandchild kept open (6-8 s). A wide margin for a loaded machine.
        assert elapsed < 5.0, elapsed
    finally:
        kill_pids(*grandchildren)
        end_children(sup)


def test_launcher_sigkill_leaves_no_grandchildren(tmp_path):
    # PR_SET_PDEATHSIG ends the shell; the guardian ends the sleep the shell started.
    launch = tmp_path / "l.toml"
    command = json.dumps(["sh", "-c", WRAPPER + "wait"])
    launch.write_text(f'name = "sigkill"\n[[process]]\nname = "wrapper"\ncommand = {command}\n')
    proc = launcher(launch)
    shell = grandchild = None
    try:
        assert proc.stdout is not None
        seen: list[str] = []
        for line in proc.stdout:  # the child's line may come before the launcher's "started"
            seen.append(line)
            shell, grandchild = pid_after(seen, "started wrapper (pid"), pid_after(seen, "grandchild")
            if shell and grandchild:
                break
        assert shell and grandchild
        assert alive(grandchild)
        proc.kill()
        proc.wait(timeout=5)
        assert wait_for(lambda: not alive(shell) and not alive(grandchild), 5.0)
    finally:
        kill_pids(proc.pid if proc.poll() is None else None, shell, grandchild)
        proc.wait(timeout=5)


def test_a_bad_log_dir_fails_before_anything_starts(tmp_path):
    (tmp_path / "file").write_text("")
    lines: list[str] = []
    sleeper = py("import time; time.sleep(30)")
    sup = Supervisor(
        spec(ProcessSpec(name="a", command=sleeper), ProcessSpec(name="b", command=sleeper)),
        sink=lines.append,
        log_dir=tmp_path / "file" / "logs",
    )
    try:
        assert sup.run(threading.Event()) == 1
        assert sup.failed is not None and sup.failed.startswith("log_dir: cannot create")
        assert not any(line.startswith("[launch] started") for line in lines)
        assert lines[-1].startswith("[launch] failed: log_dir")
    finally:
        end_children(sup)


def test_a_missing_executable_is_a_failed_start():
    lines: list[str] = []
    sleeper = ProcessSpec(name="sleeper", command=py("import time; time.sleep(30)"))
    typo = ProcessSpec(name="typo", command=["/nonexistent/lidar_driver"], required=False, backoff_s=0.05)
    sup = Supervisor(spec(sleeper, typo), sink=lines.append)
    th, stop, result = run_in_thread(sup)
    try:
        # Restarted with backoff, like a crash; the launch goes on.
        assert wait_for(lambda: sum("cannot start typo" in line for line in lines) >= 2, 5.0)
        assert any("No such file or directory" in line for line in lines)
        assert "sleeper" in sup.pids() and sup.started.is_set()
        stop.set()
        th.join(timeout=10)
        assert result == [0]
    finally:
        stop.set()
        th.join(timeout=10)
        end_children(sup)

    # Required, it ends the launch cleanly once it keeps failing, saying why.
    required = ProcessSpec(name="typo", command=["/nonexistent/lidar_driver"], max_restarts=1, backoff_s=0.05)
    sup = Supervisor(spec(sleeper, required), sink=lines.append)
    try:
        assert sup.run(threading.Event()) == 1
        assert sup.failed is not None and "No such file or directory" in sup.failed
        assert all(c.proc is None or not alive(c.proc.pid) for c in sup.children)
    finally:
        end_children(sup)


def test_an_exception_in_the_launcher_still_stops_the_processes():
    lines: list[str] = []
    sup = Supervisor(
        spec(ProcessSpec(name="sleeper", command=py("import time; time.sleep(30)"))), sink=lines.append
    )

    def broken_poll() -> None:
        raise RuntimeError("a bug in the loop")

    sup.poll = broken_poll  # type: ignore[method-assign]
    try:
        with pytest.raises(RuntimeError, match="a bug in the loop"):
            sup.run(threading.Event())
        pid = pid_after(lines, "started sleeper (pid")
        assert pid is not None and not alive(pid)
    finally:
        end_children(sup)


# -- 3. shutdown goes through every wave ------------------------------------------------------------


def test_shutdown_goes_through_every_wave_when_a_process_wont_go(monkeypatch):
    ready = py("import time; print('ready', flush=True); time.sleep(30)")
    lines: list[str] = []
    sup = Supervisor(
        spec(
            ProcessSpec(name="stuck", command=ready, stop_timeout_s=0.2),
            ProcessSpec(name="bus", command=ready, stop_last=True),
            ProcessSpec(name="rtr", command=ready),
        ),
        sink=lines.append,
    )
    sup.router = sup.children[-1]  # the last wave (no endpoint: nothing waits for it to listen)
    th, stop, result = run_in_thread(sup)
    try:
        assert wait_for(lambda: sum("ready" in line for line in lines) == 3, 10.0)
        pids = sup.pids()

        def never(*args: object, **kwargs: object) -> int:  # a process stuck in the kernel
            raise subprocess.TimeoutExpired("stuck", 5)

        stuck = sup.children[0].proc
        stuck.wait = never  # type: ignore[union-attr, method-assign]
        import runtime.launch.supervisor as supervisor

        waited = supervisor._wait_exited
        # ... and that outlives its SIGKILL: the stop gives up on it, warns, and goes on.
        monkeypatch.setattr(supervisor, "_wait_exited", lambda p, t: False if p is stuck else waited(p, t))
        stop.set()
        th.join(timeout=20)
        assert result == [0]
        assert wait_for(lambda: not alive(pids["bus"]) and not alive(pids["rtr"]), 3.0)
        assert any("stuck (pid" in line and "outlives its SIGKILL" in line for line in lines), lines
    finally:
        stop.set()
        th.join(timeout=10)
        end_children(sup)


# -- 4. a stop during the kernels' compile ------------------------------------------------------------


def test_a_stop_during_the_compile_starts_nothing(monkeypatch):
    stop = threading.Event()

    def slow_compile(launch: object) -> float:  # the operator's SIGTERM arrives meanwhile
        stop.set()
        return 0.0

    monkeypatch.setattr("runtime.precompile.compile_for_launch", slow_compile)
    lines: list[str] = []
    sup = Supervisor(
        spec(ProcessSpec(name="sleeper", command=py("import time; time.sleep(30)"))), sink=lines.append
    )
    try:
        assert sup.run(stop) == 0
        assert not any(line.startswith("[launch] started") for line in lines)
        assert all(c.proc is None for c in sup.children) and not sup.started.is_set()
    finally:
        end_children(sup)
