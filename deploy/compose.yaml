# The mrrctl stack for `mrrctl up`: docker-compose-shaped, run as local processes (services/compose.py
# documents the format). Variables set by `mrrctl up`: PYTHON (its interpreter), ROBOT (--robot),
# CLOCK (realtime, or lockstep with --lockstep), API_PORT (--port), DB (--db). MRRCTL_ZENOH_CONFIG and
# MRRCTL_ZENOH_PORT, if set, reach every service through the environment; so do MRRCTL_TOKEN and
# MRRCTL_TOKEN_FILE, the config_api's bearer token (`mrrctl up` creates ~/.config/mrrctl/token first).
# CONTROL (networked, or co-located with --co-located): where the control cycle runs; co-located, the
# plant runs it in its own process and `mrrctl up` leaves the controller service out.
# The plant and the controller each keep to a CPU of their own (cpuset; MRRCTL_PLANT_CPUS and
# MRRCTL_CONTROLLER_CPUS change them, "" lets a service run anywhere): on a 2-core machine this
# halves the controller's missed cycles (`mrrctl bench loop`), as its caches stay warm between cycles.
# Both also run under SCHED_FIFO (rt_priority; MRRCTL_RT_PRIORITY, 0 turns it off), so that an API
# request or a deployment being computed does not delay a cycle; without the permission to (root,
# CAP_SYS_NICE or `ulimit -r`) the launcher says so and runs them under the normal scheduler.
# While they run, the launcher keeps every CPU out of idle states that take longer than
# cpu_latency_us to leave (MRRCTL_CPU_LATENCY_US; 0: idle CPUs poll, "" makes no request): on a VM
# a halted CPU takes 100-300 us to wake, about doubling the loop's latency (`mrrctl bench loop`
# reports the transport floor under the same request). It needs write access to /dev/cpu_dma_latency.
# A service that fails (exits with a code other than 0, or is killed) is restarted after a backoff of
# 0.5 s, doubled for each further restart within a minute; more than 5 restarts in a minute stop the
# stack (`mrrctl up` exits with code 1). A restarted controller finds its plant in the safe stop
# (`mrrctl resume`); a restarted plant or config_api needs nothing (README, "Supervised restarts").
services:
  plant:
    command: ["${PYTHON}", "-m", "services.plant_sim", "--robot", "${ROBOT}", "--clock", "${CLOCK:-realtime}",
              "--control", "${CONTROL:-networked}"]
    environment:
      PYTHONUNBUFFERED: "1"
    ready:
      liveliness: "mrrctl/${ROBOT}/alive/plant"
      timeout_s: 60
    restart: on-failure
    restart_backoff_s: 0.5
    restart_limit_per_minute: 5
    stop_signal: SIGINT
    cpuset: "${MRRCTL_PLANT_CPUS:-0}"
    rt_priority: "${MRRCTL_RT_PRIORITY:-50}"
    cpu_latency_us: "${MRRCTL_CPU_LATENCY_US:-0}"

  controller:
    command: ["${PYTHON}", "-m", "services.controller", "--robot", "${ROBOT}", "--clock", "${CLOCK:-realtime}"]
    environment:
      PYTHONUNBUFFERED: "1"
    ready:
      liveliness: "mrrctl/${ROBOT}/alive/controller"
      timeout_s: 60
    restart: on-failure
    restart_backoff_s: 0.5
    restart_limit_per_minute: 5
    stop_signal: SIGINT
    cpuset: "${MRRCTL_CONTROLLER_CPUS:-1}"
    rt_priority: "${MRRCTL_RT_PRIORITY:-50}"
    cpu_latency_us: "${MRRCTL_CPU_LATENCY_US:-0}"

  config_api:
    command: ["${PYTHON}", "-m", "services.config_api", "--robot", "${ROBOT}", "--host", "127.0.0.1",
              "--port", "${API_PORT:-8000}", "--db", "${DB:-mrrctl.sqlite3}"]
    environment:
      PYTHONUNBUFFERED: "1"
    depends_on: [plant, controller]
    ready:
      http: "http://127.0.0.1:${API_PORT:-8000}/health"
      timeout_s: 60
    restart: on-failure
    restart_backoff_s: 0.5
    restart_limit_per_minute: 5
    stop_signal: SIGINT
