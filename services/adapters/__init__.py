"""The real robots on the bus (docs/plant-contract.md): ``ros2`` and ``franka`` put them behind their own
interfaces on the plant base every plant shares, services/plant_adapter.py (the MuJoCo simulator,
services.plant_sim, too), publishing their chain with services/topology_publisher.py."""
