"""The suite's groups as markers by module (registered in pyproject.toml; the README says how to run
each): ``bus``, the module starts service processes or Zenoh sessions (loopback); ``realtime``, its
results depend on the wall clock of a shared machine (bounds from the stall probe, time made to pass
on purpose). Everything else is the pure core. ``slow`` and ``multihost`` are marked on the tests."""
from __future__ import annotations

import pytest

from shared.runtime.deployment import forget_recent

BUS = frozenset({
    "test_api_fuzz", "test_auth", "test_bench_loop", "test_cli_model", "test_colocated", "test_compose",
    "test_config_api", "test_controller_paths", "test_deployed_path", "test_end_to_end", "test_faults",
    "test_feasibility", "test_franka_adapter", "test_hostile_messages", "test_multihost", "test_persistence",
    "test_plant_contract", "test_plant_sim_paths", "test_ports", "test_ranges", "test_recording", "test_ros2_adapter",
    "test_services_loop", "test_stalls", "test_supervision", "test_topology", "test_up", "test_view", "test_zenoh_security",
})
REALTIME = frozenset({
    "test_bench_loop", "test_controller_paths", "test_faults", "test_hostile_messages", "test_multihost",
    "test_plant_sim_paths", "test_services_loop", "test_stalls", "test_supervision",
})


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rpartition(".")[2] if item.module is not None else ""
        if module in BUS:
            item.add_marker(pytest.mark.bus)
        if module in REALTIME:
            item.add_marker(pytest.mark.realtime)


@pytest.fixture(autouse=True)
def _no_recent_deployments():
    """Every test starts without the recent models and designs (shared.runtime.deployment) of the tests before it."""
    forget_recent()
