"""The compose-style launcher (services/compose.py) with small real processes: dependency order,
readiness, a dying service stopping the stack, restarts with a backoff and a limit per minute, stop
escalation, nothing left behind."""
from __future__ import annotations

import io
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from services.compose import (Stack, StackError, highest_rt_priority, load_compose, lowest_cpu_latency,
                              realtime_threads, substitute)
from services.runtime import CPU_LATENCY_DEVICE, background_thread, request_cpu_latency
from shared.core.errors import InputError
from stacks import COMPOSE, gone
from waiting import wait_for


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "compose.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def py(code: str) -> str:
    """A one-line python command for the YAML flow list."""
    return f'["{sys.executable}", "-u", "-c", "{code}"]'


def started_and_stopped(path: Path, variables: dict) -> str:
    """The output of the stack of ``path`` started (every service ready) and stopped again."""
    out = io.StringIO()
    stack = Stack(load_compose(path, variables), out=out, colour=False)
    try:
        stack.start()
    finally:
        stack.stop()
    return out.getvalue()


def test_shipped_compose_file_orders_services_and_substitutes():
    services = load_compose(COMPOSE, {"PYTHON": "/py", "ROBOT": "r1", "CLOCK": "lockstep", "API_PORT": 8123,
                                      "DB": "/tmp/x.sqlite3"})
    names = [s.name for s in services]
    assert names.index("config_api") > names.index("plant") and names.index("config_api") > names.index("controller")
    plant = services[names.index("plant")]
    assert plant.command == ("/py", "-m", "services.plant_sim", "--robot", "r1", "--clock", "lockstep",
                             "--control", "networked")
    assert plant.ready.kind == "liveliness" and plant.ready.target == "mrrctl/r1/alive/plant"
    api = services[names.index("config_api")]
    assert "8123" in api.command and api.ready.target == "http://127.0.0.1:8123/health"
    # every service is restarted on failure, from 0.5 s on, at most 5 times a minute
    assert {(s.restart, s.restart_backoff_s, s.restart_limit_per_minute) for s in services} == {(True, 0.5, 5)}


def test_substitution_defaults_and_missing_variables():
    assert substitute("a${X}b${Y:-7}", {"X": 1}, "here") == "a1b7"
    with pytest.raises(InputError) as e:
        substitute("${NOPE}", {}, "compose services.x.command")
    assert e.value.where == "compose services.x.command" and "NOPE" in e.value.reason


@pytest.mark.parametrize("body, where, words", [
    ("a: {command: [x], depends_on: [b]}", "services.a.depends_on", "unknown service 'b'"),
    ("a: {command: [x], depends_on: [b]}\n  b: {command: [x], depends_on: [a]}", "depends_on", "cycle"),
    ("a: {command: [x], ports: [80]}", "services.a", "ports"),
    ("a: {depends_on: []}", "services.a.command", "missing"),
    ("a: {command: [x], ready: {log: x, http: y}}", "services.a.ready", "exactly one"),
    ("a: {command: [x], ready: {log: '('}}", "services.a.ready.log", "regular expression"),
    ("a: {command: [x], restart: always}", "services.a.restart", "on-failure"),
    ("a: {command: [x], restart: 'on-failure:3'}", "services.a.restart", "restart_limit_per_minute"),
    ("a: {command: [x], restart_backoff_s: 1}", "services.a.restart_backoff_s", "only with restart: on-failure"),
    ("a: {command: [x], restart: on-failure, restart_backoff_s: 0}", "services.a.restart_backoff_s", "(0, 60]"),
    ("a: {command: [x], restart: on-failure, restart_backoff_s: .inf}", "services.a.restart_backoff_s", "inf"),
    ("a: {command: [x], restart: on-failure, restart_limit_per_minute: 0}", "services.a.restart_limit_per_minute",
     "1..100"),
    ("a: {command: [x], restart: on-failure, restart_limit_per_minute: 2.5}",
     "services.a.restart_limit_per_minute", "got 2.5"),
    ("a: {command: [x], stop_signal: SIGHUP}", "services.a.stop_signal", "SIGTERM"),
    ("a: {command: [x], cpuset: 'one'}", "services.a.cpuset", "'one' is not a CPU number"),
    ("a: {command: [x], cpuset: '3-1'}", "services.a.cpuset", "'3-1'"),
    ("a: {command: [x], cpuset: '0-99999999'}", "services.a.cpuset", "go up to 4095"),
    ("a: {command: [x], rt_priority: high}", "services.a.rt_priority", "whole number from 0 to 99"),
    ("a: {command: [x], rt_priority: 100}", "services.a.rt_priority", "got '100'"),
    ("a: {command: [x], rt_priority: -1}", "services.a.rt_priority", "got '-1'"),
    ("a: {command: [x], cpu_latency_us: low}", "services.a.cpu_latency_us", "whole number of µs"),
    ("a: {command: [x], cpu_latency_us: -5}", "services.a.cpu_latency_us", "got '-5'"),
    ("a: {command: [x], cpu_latency_us: 3000000000}", "services.a.cpu_latency_us", "from 0 to 2000000000"),
])
def test_bad_compose_files_name_the_field(tmp_path, body, where, words):
    path = write(tmp_path, f"services:\n  {body}\n")
    with pytest.raises(InputError) as e:
        load_compose(path, {})
    assert where in e.value.where and words in e.value.reason


def test_cpuset_pins_a_service_and_a_missing_cpu_is_left_out(tmp_path):
    shown = "import os, time; print('cpus', sorted(os.sched_getaffinity(0))); time.sleep(60)"
    path = write(tmp_path, f"""
        services:
          pinned: {{command: {py(shown)}, cpuset: "${{CPUS}}", ready: {{log: cpus}}}}
          missing: {{command: {py(shown)}, cpuset: "4095", ready: {{log: cpus}}}}
          free: {{command: {py(shown)}, cpuset: "", ready: {{log: cpus}}}}
        """)
    text, every = started_and_stopped(path, {"CPUS": "0"}), sorted(os.sched_getaffinity(0))
    assert "pinned  | cpus [0]" in text
    assert f"missing | cpus {every}" in text and "missing | cpuset [4095]: no such CPU here" in text
    assert f"free    | cpus {every}" in text
    shipped = load_compose(COMPOSE, {"PYTHON": "p", "ROBOT": "r", "API_PORT": 1, "DB": "d"})
    assert {s.name: s.cpuset for s in shipped} == {"plant": {0}, "controller": {1}, "config_api": frozenset()}


def latency_requests_held() -> int:
    """How many PM QoS requests this process (the launcher) holds open."""
    fds = Path("/proc/self/fd")
    return sum(1 for fd in fds.iterdir() if _target(fd) == CPU_LATENCY_DEVICE)


def _target(fd: Path) -> str:
    try:
        return os.readlink(fd)
    except OSError:  # closed meanwhile (e.g. the listing's own descriptor)
        return ""


def test_cpu_latency_is_held_by_the_launcher_while_the_service_runs(tmp_path):
    path = write(tmp_path, f"""
        services:
          awake: {{command: {py("import time; print('up'); time.sleep(60)")}, cpu_latency_us: "${{US}}",
                  ready: {{log: up}}}}
          normal: {{command: {py("import time; print('up'); time.sleep(60)")}, ready: {{log: up}}}}
        """)
    services = load_compose(path, {"US": "7"})
    assert {s.name: s.cpu_latency_us for s in services} == {"awake": 7, "normal": None}
    probe = request_cpu_latency(2_000_000_000)  # whether this machine lets us (the request changes nothing)
    permitted = probe is not None
    if permitted:
        os.close(probe)
    before, out = latency_requests_held(), io.StringIO()
    stack = Stack(services, out=out, colour=False)
    try:
        stack.start()
        held = latency_requests_held() - before
        if permitted:
            current = struct.unpack("=i", Path(CPU_LATENCY_DEVICE).read_bytes()[:4])[0]
            assert held == 1 and current <= 7  # the machine's limit is the strictest request
        else:
            assert held == 0 and "awake  | cpu_latency_us 7: not permitted here" in out.getvalue()
        stack.service("awake").process.kill()  # it dies: its request ends when the launcher stops it
        wait_for(lambda: stack.service("awake").exit_code() is not None, "the service's end")
    finally:
        stack.stop()
    assert latency_requests_held() == before
    shipped = load_compose(COMPOSE, {"PYTHON": "p", "ROBOT": "r", "API_PORT": 1, "DB": "d"})
    assert {s.name: s.cpu_latency_us for s in shipped} == {"plant": 0, "controller": 0, "config_api": None}
    assert lowest_cpu_latency(shipped) == 0 and lowest_cpu_latency(()) is None


def fifo_permitted() -> bool:
    """Whether this machine lets a process take SCHED_FIFO (tried in a throwaway one)."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def test_a_background_thread_leaves_sched_fifo_and_the_loop_keeps_it():
    seen = {}

    def record(key: str) -> None:
        seen[key] = os.sched_getscheduler(0)

    with realtime_threads(50) as granted:
        plain = threading.Thread(target=record, args=("before",))  # what a thread of the service inherits
        plain.start()
        plain.join()
        background_thread(lambda: record("after"), "test-background").join()
        loop_policy = os.sched_getscheduler(0)
    assert seen == {"before": os.SCHED_FIFO if granted else os.SCHED_OTHER, "after": os.SCHED_OTHER}
    assert loop_policy == (os.SCHED_FIFO if granted else os.SCHED_OTHER)  # only the background thread changed


def test_rt_priority_runs_a_service_and_its_later_threads_under_sched_fifo(tmp_path):
    shown = ("import os, threading, time; t = threading.Thread(target=lambda: print('policies', "
             "os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)); t.start(); t.join(); time.sleep(60)")
    path = write(tmp_path, f"""
        services:
          realtime: {{command: {py(shown)}, rt_priority: "${{PRIORITY}}", ready: {{log: policies}}}}
          normal: {{command: {py(shown)}, ready: {{log: policies}}}}
        """)
    text = started_and_stopped(path, {"PRIORITY": "50"})
    assert f"normal   | policies {os.SCHED_OTHER} 0" in text
    if fifo_permitted():
        assert f"realtime | policies {os.SCHED_FIFO} 50" in text
    else:
        assert "realtime | rt_priority 50: not permitted here" in text
        assert f"realtime | policies {os.SCHED_OTHER} 0" in text
    shipped = load_compose(COMPOSE, {"PYTHON": "p", "ROBOT": "r", "API_PORT": 1, "DB": "d"})
    assert {s.name: s.rt_priority for s in shipped} == {"plant": 50, "controller": 50, "config_api": 0}
    assert highest_rt_priority(shipped) == 50 and highest_rt_priority(()) == 0


def test_realtime_threads_reach_threads_started_inside_and_the_caller_gets_its_policy_back():
    seen = {}

    def policy() -> tuple[int, int]:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    def caller() -> None:  # not pytest's own thread: that one keeps its policy whatever happens
        seen["before"] = policy()
        with realtime_threads(7) as granted:
            inner = threading.Thread(target=lambda: seen.setdefault("inner", policy()))
            inner.start()
            inner.join()
        seen["granted"], seen["after"] = granted, policy()
        with realtime_threads(0) as nothing:
            seen["zero"] = nothing, policy()

    thread = threading.Thread(target=caller)
    thread.start()
    thread.join()
    normal = (os.SCHED_OTHER, 0)
    assert seen["before"] == normal and seen["after"] == normal and seen["zero"] == (False, normal)
    assert seen["granted"] == fifo_permitted()
    assert seen["inner"] == ((os.SCHED_FIFO, 7) if seen["granted"] else normal)


def test_dependency_order_readiness_prefixes_and_clean_stop(tmp_path):
    # b may start only once a has printed its ready line; b records whether a's marker file existed
    marker = tmp_path / "a-ready"
    path = write(tmp_path, f"""
        services:
          b:
            command: {py(f"import os, time; print('b saw a ready:', os.path.exists(r'{marker}')); time.sleep(60)")}
            depends_on: [a]
            ready: {{log: "b saw"}}
          a:
            command: {py(f"import time; time.sleep(0.3); open(r'{marker}', 'w').close(); print('a up'); "
                         "time.sleep(60)")}
            ready: {{log: "a up"}}
        """)
    out = io.StringIO()
    stack = Stack(load_compose(path, {}), out=out, colour=False)
    try:
        stack.start()
        pids = stack.pids
        assert len(pids) == 2 and not any(gone(p) for p in pids)
    finally:
        stack.stop()
    text = out.getvalue()
    assert "b | b saw a ready: True" in text and "a | a up" in text
    assert all(gone(p) for p in pids)


def test_a_dying_service_stops_the_stack_with_failure(tmp_path):
    path = write(tmp_path, f"""
        services:
          steady:
            command: {py("import time; print('up'); time.sleep(60)")}
            ready: {{log: up}}
          fragile:
            command: {py("import time, sys; print('up'); time.sleep(0.5); sys.exit(3)")}
            ready: {{log: up}}
        """)
    out = io.StringIO()
    with Stack(load_compose(path, {}), out=out, colour=False) as stack:
        stack.start()
        pids = stack.pids
        assert stack.supervise(threading.Event()) == 1
    assert "fragile exited with code 3" in out.getvalue()
    assert all(gone(p) for p in pids)


def test_restart_on_failure_backs_off_and_stops_the_stack_beyond_its_limit(tmp_path):
    # each start appends its time to a file: the gaps between starts are its 0.3 s life plus the
    # backoff (0.2, then 0.4 s)
    starts = tmp_path / "starts"
    code = (f"import sys, time; open(r'{starts}', 'a').write(str(time.monotonic()) + ' '); print('up'); "
            "time.sleep(0.3); sys.exit(1)")
    path = write(tmp_path, f"""
        services:
          steady:
            command: {py("import time; print('up'); time.sleep(60)")}
            ready: {{log: up}}
          flaky:
            command: {py(code)}
            ready: {{log: up}}
            restart: on-failure
            restart_backoff_s: 0.2
            restart_limit_per_minute: 2
        """)
    out = io.StringIO()
    with Stack(load_compose(path, {}), out=out, colour=False) as stack:
        stack.start()
        steady = stack.service("steady").process.pid
        assert stack.supervise(threading.Event()) == 1
        assert not gone(steady)  # the others ran on through the restarts
    text = out.getvalue()
    assert "flaky exited with code 1; restart 1 within a minute (limit 2) in 0.2 s" in text
    assert "flaky exited with code 1; restart 2 within a minute (limit 2) in 0.4 s" in text
    assert ("flaky exited with code 1: it failed 3 times within a minute, beyond its restart_limit_per_minute "
            "of 2; stopping the stack") in text
    assert text.count("restarting flaky") == 2 and "restart 3" not in text
    times = [float(t) for t in starts.read_text().split()]
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert len(times) == 3 and gaps[0] >= 0.5 and gaps[1] >= 0.7, gaps  # doubled (machine stalls only add)
    assert gone(steady)


def test_a_killed_service_is_restarted_and_reported_ready_again(tmp_path):
    path = write(tmp_path, f"""
        services:
          worker:
            command: {py("import time; time.sleep(0.3); print('up'); time.sleep(60)")}
            ready: {{log: up}}
            restart: on-failure
            restart_backoff_s: 0.1
        """)
    out, stop = io.StringIO(), threading.Event()
    with Stack(load_compose(path, {}), out=out, colour=False) as stack:
        stack.start()
        first = stack.pids[0]
        watcher = threading.Thread(target=lambda: stop.set() if stack.supervise(stop) == 0 else None)
        watcher.start()
        try:
            os.kill(first, signal.SIGKILL)
            wait_for(lambda: "worker is ready again" in out.getvalue(), "the restarted worker ready")
            assert stack.pids and stack.pids[0] != first and not gone(stack.pids[0])
        finally:
            stop.set()
            watcher.join(10)
        pids = stack.pids
    text = out.getvalue()
    assert "worker exited with code -9 (SIGKILL); restart 1 within a minute (limit 5) in 0.1 s" in text
    assert "stopping the stack" not in text and all(gone(p) for p in pids)


def test_not_ready_in_time_and_dying_before_ready_raise(tmp_path):
    path = write(tmp_path, f"""
        services:
          mute:
            command: {py("import time; time.sleep(60)")}
            ready: {{log: never, timeout_s: 0.5}}
        """)
    with Stack(load_compose(path, {}), out=io.StringIO(), colour=False) as stack:
        with pytest.raises(StackError, match="not ready within 0.5 s"):
            stack.start()
        pids = stack.pids
    assert all(gone(p) for p in pids)
    path = write(tmp_path, f"""
        services:
          broken:
            command: {py("import sys; sys.exit(5)")}
            ready: {{log: never}}
        """)
    with Stack(load_compose(path, {}), out=io.StringIO(), colour=False) as stack:
        with pytest.raises(StackError, match="exited with code 5 before it was ready"):
            stack.start()


def test_stop_escalates_to_sigkill_and_reaches_grandchildren(tmp_path):
    # the service ignores SIGTERM and leaves a grandchild behind: both must be gone after stop()
    pidfile = tmp_path / "grandchild.pid"
    code = (f"import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            f"p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
            f"open(r'{pidfile}', 'w').write(str(p.pid)); print('up'); time.sleep(60)")
    path = write(tmp_path, f"""
        services:
          stubborn:
            command: {py(code)}
            ready: {{log: up}}
            stop_grace_s: 0.5
        """)
    stack = Stack(load_compose(path, {}), out=io.StringIO(), colour=False)
    stack.start()
    pid, grandchild = stack.pids[0], int(pidfile.read_text())
    started = time.monotonic()
    stack.stop()
    assert time.monotonic() - started >= 0.5  # it waited the grace period first
    deadline = time.monotonic() + 5
    while not gone(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert gone(pid) and gone(grandchild)
