"""A compose-style launcher: the services of deploy/compose.yaml run as local processes.

The file follows docker compose's shape, for processes instead of containers::

    services:
      NAME:
        command: [ARG, ...]             # ${VAR} and ${VAR:-default} are substituted
        environment: {KEY: VALUE}       # added to the launcher's environment
        depends_on: [OTHER, ...]        # started only once these are ready
        ready:                          # one readiness check, optional (else ready once started)
          log: REGEX                    #   a line of its output matches
          http: URL                     #   GET answers 2xx
          liveliness: KEYEXPR           #   a Zenoh liveliness token is declared
          timeout_s: 60
        restart: "no" | on-failure      # default "no": the stack stops when a service dies; on-failure:
                                        #   one that exits with a code other than 0 (or a signal) is
                                        #   started again after a backoff, and the stack stops only when
                                        #   it fails more than restart_limit_per_minute times in 60 s
        restart_backoff_s: 0.5          # the delay before its first restart, doubled for each further
                                        #   restart within the last 60 s (0.5, 1, 2, 4 ... s)
        restart_limit_per_minute: 5     # restarts it may have within any 60 s
        stop_signal: SIGTERM | SIGINT   # sent first on stop; SIGKILL after stop_grace_s
        stop_grace_s: 5
        cpuset: "1"                     # CPUs it may run on ("0-3", "0,2"); "" or absent: any.
                                        #   CPUs this machine lacks are left out (none left: any)
        rt_priority: 50                 # SCHED_FIFO at this priority (1-99; 0 or absent: the normal
                                        #   scheduler), as a real-time control thread is run; needs
                                        #   CAP_SYS_NICE or an rtprio limit, else it runs normally
        cpu_latency_us: 0               # while it runs, no CPU enters an idle state whose exit takes
                                        #   longer than this (a PM QoS request, as cyclictest makes;
                                        #   0: idle CPUs poll); "" or absent: no request. Needs write
                                        #   access to /dev/cpu_dma_latency, else it runs without

``Stack`` starts the services in dependency order, prefixes (and colours, on a terminal) their
output lines, supervises them, and stops them in reverse order.
"""
from __future__ import annotations

import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TextIO

import httpx
import yaml

from services.bus import LivelinessWatch
from services.runtime import CPU_LATENCY_DEVICE, release_cpu_latency, request_cpu_latency
from shared.core.errors import InputError

COMPOSE_FILE = Path(__file__).resolve().parents[1] / "deploy" / "compose.yaml"  # the robot stack

READY_KINDS = ("log", "http", "liveliness")
_VARIABLE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")
_SERVICE_KEYS = {"command", "environment", "depends_on", "ready", "restart", "stop_signal", "stop_grace_s", "cpuset",
                "rt_priority", "cpu_latency_us", "restart_backoff_s", "restart_limit_per_minute"}
_RESTART_KEYS = ("restart_backoff_s", "restart_limit_per_minute")  # only with restart: on-failure
HTTP_CHECK_TIMEOUT_S = 0.2  # an http ready check waits no longer (the supervisor looks at every service in turn)
RESTART_WINDOW_S = 60.0  # restart_limit_per_minute counts the restarts within this window
MAX_RESTART_BACKOFF_S = 60.0
MAX_RESTARTS_PER_MINUTE = 100
_CPU_RANGE = re.compile(r"(\d+)(?:-(\d+))?")
MAX_CPU = 4095  # the highest CPU number a cpuset may name
MAX_RT_PRIORITY = 99  # SCHED_FIFO priorities are 1..99 on Linux
MAX_CPU_LATENCY_US = 2_000_000_000  # the device's own default: no limit
_COLOURS = ("36", "33", "35", "32", "34", "31")


@dataclass(frozen=True)
class Ready:
    kind: str  # one of READY_KINDS
    target: str  # regex, URL or key expression
    timeout_s: float = 60.0


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    command: tuple[str, ...]
    environment: dict
    depends_on: tuple[str, ...] = ()
    ready: Ready | None = None
    restart: bool = False  # restart: on-failure
    restart_backoff_s: float = 0.5
    restart_limit_per_minute: int = 5
    stop_signal: int = signal.SIGTERM
    stop_grace_s: float = 5.0
    cpuset: frozenset[int] = frozenset()  # empty: any CPU
    rt_priority: int = 0  # SCHED_FIFO priority; 0: the normal scheduler
    cpu_latency_us: int | None = None  # the idle-exit latency held while it runs; None: no request


class StackError(RuntimeError):
    """A service died, or did not become ready in time."""


# ---------------------------------------------------------------------------------------------
# The compose file
# ---------------------------------------------------------------------------------------------
def substitute(text: str, variables: dict, where: str) -> str:
    """``${VAR}`` and ``${VAR:-default}`` replaced from ``variables``."""
    def value(m: re.Match) -> str:
        name, default = m.group(1), m.group(2)
        if name in variables:
            return str(variables[name])
        if default is not None:
            return default
        raise InputError(where, f"variable ${{{name}}} is not set")
    return _VARIABLE.sub(value, text)


def _strings(value, where: str) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, (str, int, float)) and not isinstance(v, bool)
                                              for v in value):
        raise InputError(where, "must be a list of strings")
    return [str(v) for v in value]


def _cpuset(text: str, where: str) -> frozenset[int]:
    """``"0-3"``, ``"0,2"``, ``"1"`` -> the CPU numbers; ``""`` -> none (any CPU)."""
    cpus: set[int] = set()
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = _CPU_RANGE.fullmatch(part)
        if m is None or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
            raise InputError(where, f"{part!r} is not a CPU number or range (e.g. \"1\", \"0-3\", \"0,2\")")
        if int(m.group(2) or m.group(1)) > MAX_CPU:
            raise InputError(where, f"{part!r}: CPU numbers go up to {MAX_CPU}")
        cpus.update(range(int(m.group(1)), int(m.group(2) or m.group(1)) + 1))
    return frozenset(cpus)


def _whole_number(text: str, where: str, highest: int, empty, unit: str = ""):
    """``"50"`` -> 50; ``""`` -> ``empty`` (rt_priority: 0, the normal scheduler; cpu_latency_us: None,
    no request); InputError for anything but a whole number from 0 to ``highest``."""
    if not text.strip():
        return empty
    if not re.fullmatch(r"\d+", text.strip()) or int(text) > highest:
        raise InputError(where, f"must be a whole number{unit} from 0 to {highest}, got {text!r}")
    return int(text)


def _service(name: str, data, variables: dict, where: str) -> ServiceSpec:
    if not isinstance(data, dict):
        raise InputError(where, "must be a mapping")
    extra = set(data) - _SERVICE_KEYS
    if extra:
        raise InputError(where, f"unknown field(s) {sorted(extra)}; allowed: {sorted(_SERVICE_KEYS)}")
    if "command" not in data:
        raise InputError(f"{where}.command", "missing")
    command = tuple(substitute(a, variables, f"{where}.command") for a in _strings(data["command"], f"{where}.command"))
    if not command:
        raise InputError(f"{where}.command", "must not be empty")
    env = data.get("environment", {})
    if not isinstance(env, dict):
        raise InputError(f"{where}.environment", "must be a mapping of name -> value")
    env = {str(k): substitute(str(v), variables, f"{where}.environment.{k}") for k, v in env.items()}
    depends = tuple(_strings(data.get("depends_on", []), f"{where}.depends_on"))
    ready = None
    if "ready" in data:
        r, w = data["ready"], f"{where}.ready"
        if not isinstance(r, dict):
            raise InputError(w, f"must be a mapping with one of {list(READY_KINDS)}")
        kinds = [k for k in r if k in READY_KINDS]
        extra = set(r) - set(READY_KINDS) - {"timeout_s"}
        if len(kinds) != 1 or extra:
            raise InputError(w, f"needs exactly one of {list(READY_KINDS)} (and optionally timeout_s), got {sorted(r)}")
        timeout = r.get("timeout_s", 60.0)
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not timeout > 0:
            raise InputError(f"{w}.timeout_s", f"must be a positive number of seconds, got {timeout!r}")
        target = substitute(str(r[kinds[0]]), variables, f"{w}.{kinds[0]}")
        if kinds[0] == "log":
            try:
                re.compile(target)
            except re.error as e:
                raise InputError(f"{w}.log", f"not a regular expression: {e}") from None
        ready = Ready(kinds[0], target, float(timeout))
    restart = _restart_policy(data, where)
    stop_name = str(data.get("stop_signal", "SIGTERM"))
    if stop_name not in ("SIGTERM", "SIGINT"):
        raise InputError(f"{where}.stop_signal", f"must be SIGTERM or SIGINT, got {stop_name!r}")
    grace = data.get("stop_grace_s", 5.0)
    if isinstance(grace, bool) or not isinstance(grace, (int, float)) or not grace > 0:
        raise InputError(f"{where}.stop_grace_s", f"must be a positive number of seconds, got {grace!r}")

    def field(key: str) -> str:
        return substitute(str(data.get(key, "")), variables, f"{where}.{key}")
    return ServiceSpec(name, command, env, depends, ready, *restart, getattr(signal, stop_name), float(grace),
                       _cpuset(field("cpuset"), f"{where}.cpuset"),
                       _whole_number(field("rt_priority"), f"{where}.rt_priority", MAX_RT_PRIORITY, 0),
                       _whole_number(field("cpu_latency_us"), f"{where}.cpu_latency_us", MAX_CPU_LATENCY_US, None,
                                     " of µs"))


def _restart_policy(data: dict, where: str) -> tuple[bool, float, int]:
    """(restart on failure, first backoff in s, restarts allowed within a minute) of a service."""
    restart = str(data.get("restart", "no"))
    if restart not in ("no", "on-failure"):
        raise InputError(f"{where}.restart", f"must be 'no' or 'on-failure' (restart_limit_per_minute bounds the "
                                             f"restarts), got {restart!r}")
    if restart == "no":
        given = [k for k in _RESTART_KEYS if k in data]
        if given:
            raise InputError(f"{where}.{given[0]}", "applies only with restart: on-failure")
        return False, ServiceSpec.restart_backoff_s, ServiceSpec.restart_limit_per_minute
    backoff = data.get("restart_backoff_s", ServiceSpec.restart_backoff_s)
    if isinstance(backoff, bool) or not isinstance(backoff, (int, float)) or not 0 < backoff <= MAX_RESTART_BACKOFF_S:
        raise InputError(f"{where}.restart_backoff_s", f"must be a number of seconds in (0, {MAX_RESTART_BACKOFF_S:g}], "
                                                       f"got {backoff!r}")
    limit = data.get("restart_limit_per_minute", ServiceSpec.restart_limit_per_minute)
    if type(limit) is not int or not 1 <= limit <= MAX_RESTARTS_PER_MINUTE:
        raise InputError(f"{where}.restart_limit_per_minute", f"must be an integer in 1..{MAX_RESTARTS_PER_MINUTE}, "
                                                              f"got {limit!r}")
    return True, float(backoff), limit


def load_compose(path: str | Path, variables: dict) -> tuple[ServiceSpec, ...]:
    """The services of a compose file in a dependency order (dependencies first)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as e:
        raise InputError("compose", f"cannot read {path}: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise InputError("compose", f"{path.name} is not valid YAML: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("services"), dict) or not data["services"]:
        raise InputError("compose", f"{path.name} needs a non-empty 'services' mapping")
    specs = {name: _service(str(name), body, variables, f"compose services.{name}")
             for name, body in data["services"].items()}
    for spec in specs.values():
        for dep in spec.depends_on:
            if dep not in specs:
                raise InputError(f"compose services.{spec.name}.depends_on", f"unknown service {dep!r}")
    ordered: list[ServiceSpec] = []
    visiting: set[str] = set()

    def visit(name: str, chain: tuple[str, ...]):
        if any(s.name == name for s in ordered):
            return
        if name in visiting:
            raise InputError(f"compose services.{name}.depends_on",
                             f"dependency cycle {' -> '.join(chain + (name,))}")
        visiting.add(name)
        for dep in specs[name].depends_on:
            visit(dep, chain + (name,))
        ordered.append(specs[name])

    for name in specs:
        visit(name, ())
    return tuple(ordered)


def stack_services(robot: str, clock: str, api_port: int, db: str | Path,
                   compose: Path = COMPOSE_FILE, co_located: bool = False) -> tuple[ServiceSpec, ...]:
    """The services of the compose file for one robot stack (the variables its commands use).
    ``co_located``: CONTROL=co-located (the plant runs the control cycle) and no controller service."""
    variables = {"PYTHON": sys.executable, "ROBOT": robot, "CLOCK": clock, "API_PORT": api_port,
                 "DB": str(Path(db).resolve()), "CONTROL": "co-located" if co_located else "networked"}
    services = load_compose(compose, {**os.environ, **variables})
    if not co_located:
        return services
    return tuple(replace(s, depends_on=tuple(d for d in s.depends_on if d != "controller"))
                 for s in services if s.name != "controller")


# ---------------------------------------------------------------------------------------------
# Running it
# ---------------------------------------------------------------------------------------------
def set_realtime(pid: int, priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for the thread ``pid`` (0: the calling one); False where the OS has
    no such policy or refuses it. A process that is gone already counts as done (its supervisor tells)."""
    if not hasattr(os, "SCHED_FIFO"):
        return False
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return False
    except ProcessLookupError:
        pass
    return True


def highest_rt_priority(services: tuple[ServiceSpec, ...]) -> int:
    """The SCHED_FIFO priority a stack's real-time services run at (0: none asks for one)."""
    return max((spec.rt_priority for spec in services), default=0)


@contextmanager
def realtime_threads(priority: int):
    """Threads started inside run under SCHED_FIFO at ``priority`` (e.g. a Zenoh session's network
    threads, opened here so that an observer keeps pace with real-time services); the calling thread
    gets its own policy back on leaving. Yields whether the policy was granted (0: nothing is done)."""
    before = (os.sched_getscheduler(0), os.sched_getparam(0)) if priority and hasattr(os, "SCHED_FIFO") else None
    granted = before is not None and set_realtime(0, priority)
    try:
        yield granted
    finally:
        if granted:
            os.sched_setscheduler(0, *before)


def lowest_cpu_latency(services: tuple[ServiceSpec, ...]) -> int | None:
    """The strictest idle-exit latency a stack's services hold (None: none asks for one)."""
    return min((s.cpu_latency_us for s in services if s.cpu_latency_us is not None), default=None)


_handed_out: set[int] = set()  # free_port's answers in this process


def _ephemeral_low() -> int:
    """The lowest port of the kernel's ephemeral range (Linux; the IANA 49152 elsewhere)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 49152


def free_port() -> int:
    """A TCP port free on the loopback now, for stacks run side by side (tests, benchmarks): drawn
    below the kernel's ephemeral range, so that no outgoing connection (a Zenoh session's) and no
    port-0 bind takes it before its service binds it, and never the same twice in a process."""
    high = _ephemeral_low()
    low = max(1024, high - 16384)
    rng = random.SystemRandom()
    for _ in range(100 if high - low >= 1024 else 0):  # (no room below the range: no draw)
        port = rng.randrange(low, high)
        if port in _handed_out:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _handed_out.add(port)
        return port
    with socket.socket() as s:  # no room below the ephemeral range: the kernel's choice
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Running:
    """One service's process, its output reader and its readiness."""

    def __init__(self, spec: ServiceSpec, prefix: str, out: TextIO, out_lock: threading.Lock, env: dict):
        self.spec = spec
        self.restart_times: list[float] = []  # time.monotonic() of its restarts within the last minute
        self.restart_at: float | None = None  # when its pending restart is due (its backoff)
        self._prefix, self._out, self._out_lock, self._env = prefix, out, out_lock, env
        self.matched = threading.Event()  # its output matched the log ready check
        self.ready = False
        self.started = 0.0  # time.monotonic() of the last start
        self.process: subprocess.Popen | None = None
        self._reader: threading.Thread | None = None
        self._latency_fd: int | None = None  # its cpu_latency_us request, held while it runs

    def start(self) -> None:
        self.matched.clear()
        self.ready = False
        self.started = time.monotonic()
        # own session: a Ctrl-C at the terminal reaches the launcher only, which stops things in order
        self.process = subprocess.Popen(list(self.spec.command), env={**self._env, **self.spec.environment},
                                        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True, bufsize=1, start_new_session=True)
        self._pin(self.process.pid)
        self._prioritise(self.process.pid)
        self._hold_cpus_awake()
        self._reader = threading.Thread(target=self._read, args=(self.process,), daemon=True,
                                        name=f"log-{self.spec.name}")
        self._reader.start()

    def _pin(self, pid: int) -> None:
        """Keep the new process (still a single thread: its later threads inherit this) on its cpuset."""
        if not self.spec.cpuset or not hasattr(os, "sched_setaffinity"):  # not Linux: no pinning
            return
        cpus = self.spec.cpuset & os.sched_getaffinity(0)
        if not cpus:
            self._write(f"cpuset {sorted(self.spec.cpuset)}: no such CPU here, running on any")
        else:
            try:
                os.sched_setaffinity(pid, cpus)
            except ProcessLookupError:  # it died at once: supervision reports that
                pass

    def _prioritise(self, pid: int) -> None:
        """Run the new process (still one thread: its later threads inherit this) under SCHED_FIFO."""
        if self.spec.rt_priority and not set_realtime(pid, self.spec.rt_priority):
            self._write(f"rt_priority {self.spec.rt_priority}: not permitted here (needs CAP_SYS_NICE or an "
                        "rtprio limit), running under the normal scheduler")

    def _hold_cpus_awake(self) -> None:
        """Its cpu_latency_us request, held by the launcher until the service stops."""
        latency = self.spec.cpu_latency_us
        if latency is None or self._latency_fd is not None:
            return
        self._latency_fd = request_cpu_latency(latency)
        if self._latency_fd is None:
            self._write(f"cpu_latency_us {latency}: not permitted here (needs write access to "
                        f"{CPU_LATENCY_DEVICE}), running without")

    def _read(self, process: subprocess.Popen) -> None:
        pattern = re.compile(self.spec.ready.target) if self.spec.ready and self.spec.ready.kind == "log" else None
        for line in process.stdout:
            line = line.rstrip("\n")
            if pattern is not None and pattern.search(line):
                self.matched.set()
            self._write(line)

    def _write(self, line: str) -> None:
        with self._out_lock:
            self._out.write(f"{self._prefix}{line}\n")
            self._out.flush()

    def exit_code(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def stop(self) -> None:
        p = self.process
        if p is not None and p.poll() is None:
            _signal_group(p, self.spec.stop_signal)
            try:
                p.wait(self.spec.stop_grace_s)
            except subprocess.TimeoutExpired:
                _signal_group(p, signal.SIGKILL)
                p.wait()
            _signal_group(p, signal.SIGKILL)  # anything the service left running in its group
        self._join_reader()
        self.process, self.ready = None, False
        release_cpu_latency(self._latency_fd)
        self._latency_fd = None

    def _join_reader(self) -> None:
        if self._reader is not None:
            self._reader.join(2.0)


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def _signal_group(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass


class Stack:
    """The services of a compose file as running processes: ``start``, ``supervise``, ``stop``."""

    def __init__(self, services: tuple[ServiceSpec, ...], *, env: dict | None = None, out: TextIO | None = None,
                 colour: bool | None = None, session=None):
        """``session``: the Zenoh session that answers liveliness ready checks (needed only if a
        service's ready check is one): at once, from the tokens it sees (services.bus.LivelinessWatch),
        so that no check holds up the supervision of the other services."""
        self.out = out or sys.stdout
        if colour is None:
            colour = self.out.isatty() and "NO_COLOR" not in os.environ
        width = max(len(s.name) for s in services)
        self._lock = threading.Lock()
        env = dict(os.environ if env is None else env)
        self.services = []
        for k, s in enumerate(services):
            prefix = f"{s.name:<{width}} | "
            if colour:
                prefix = f"\x1b[{_COLOURS[k % len(_COLOURS)]}m{prefix}\x1b[0m"
            self.services.append(_Running(s, prefix, self.out, self._lock, env))
        self._liveliness = None if session is None else LivelinessWatch(session)
        self._width = width

    def say(self, text: str) -> None:
        """A launcher message, prefixed like the services' lines."""
        with self._lock:
            self.out.write(f"{'up':<{self._width}} | {text}\n")
            self.out.flush()

    def service(self, name: str) -> _Running:
        return next(r for r in self.services if r.spec.name == name)

    @property
    def pids(self) -> list[int]:
        return [r.process.pid for r in self.services if r.process is not None]

    def _is_ready(self, r: _Running) -> bool:
        check = r.spec.ready
        if check is None:
            return True
        if check.kind == "log":
            return r.matched.is_set()
        if check.kind == "http":
            try:
                return httpx.get(check.target, timeout=HTTP_CHECK_TIMEOUT_S).is_success
            except httpx.HTTPError:
                return False
        if self._liveliness is None:
            raise StackError(f"service {r.spec.name}: a liveliness ready check needs a bus session")
        return self._liveliness.alive(check.target)

    def start(self, stop: threading.Event | None = None) -> None:
        """Start every service once its dependencies are ready; return when all are ready.
        StackError if one dies or misses its ready timeout; returns early if ``stop`` is set."""
        stop = stop or threading.Event()
        while not stop.is_set():
            ready = {r.spec.name for r in self.services if r.ready}
            if len(ready) == len(self.services):
                return
            for r in self.services:
                if r.process is None and all(d in ready for d in r.spec.depends_on):
                    self.say(f"starting {r.spec.name}: {' '.join(r.spec.command)}")
                    r.start()
                elif r.process is not None and not r.ready:
                    code = r.exit_code()
                    if code is not None:
                        raise StackError(f"service {r.spec.name} exited with code {code} before it was ready")
                    if self._is_ready(r):
                        r.ready = True
                        self.say(f"{r.spec.name} is ready ({time.monotonic() - r.started:.1f} s)")
                    elif time.monotonic() - r.started > r.spec.ready.timeout_s:
                        raise StackError(f"service {r.spec.name} not ready within {r.spec.ready.timeout_s:g} s "
                                         f"({r.spec.ready.kind}: {r.spec.ready.target})")
            stop.wait(0.05)

    def supervise(self, stop: threading.Event) -> int:
        """Watch the services until ``stop`` is set (-> 0): a failed one with ``restart: on-failure`` is
        started again after its backoff (each restart said, and when it is ready again); -> 1 (said,
        naming it) when one dies without that policy or beyond its restart limit, or is not ready again
        in time."""
        while not stop.wait(0.1):
            for r in self.services:
                problem = self._watch(r, time.monotonic())
                if problem is not None:
                    self.say(f"{problem}; stopping the stack")
                    return 1
        return 0

    def _watch(self, r: _Running, now: float) -> str | None:
        """One look at one service: restart it when due; what ends the stack, if anything."""
        spec = r.spec
        if r.restart_at is not None:
            if now >= r.restart_at:
                r.restart_at = None
                self.say(f"restarting {spec.name}: {' '.join(spec.command)}")
                r.start()
            return None
        code = r.exit_code()
        if code is None:
            if not r.ready and self._is_ready(r):
                r.ready = True
                self.say(f"{spec.name} is ready again ({now - r.started:.1f} s after its restart)")
            elif not r.ready and now - r.started > spec.ready.timeout_s:
                return f"{spec.name} not ready within {spec.ready.timeout_s:g} s of its restart"
            return None
        how = f"{spec.name} exited with code {code}" + (f" ({_signal_name(-code)})" if code < 0 else "")
        if code == 0 or not spec.restart:
            return how
        r.restart_times = [t for t in r.restart_times if now - t < RESTART_WINDOW_S]
        if len(r.restart_times) >= spec.restart_limit_per_minute:
            return (f"{how}: it failed {len(r.restart_times) + 1} times within a minute, beyond its "
                    f"restart_limit_per_minute of {spec.restart_limit_per_minute}")
        delay = spec.restart_backoff_s * 2 ** len(r.restart_times)
        r.restart_times.append(now)
        r.restart_at = now + delay
        self.say(f"{how}; restart {len(r.restart_times)} within a minute (limit {spec.restart_limit_per_minute}) "
                 f"in {delay:g} s")
        return None

    def stop(self) -> None:
        """Stop every service, dependants first; nothing is left running. ``start`` may follow."""
        for r in reversed(self.services):
            if r.process is not None and r.exit_code() is None:
                self.say(f"stopping {r.spec.name}")
            r.stop()

    def __enter__(self) -> "Stack":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
