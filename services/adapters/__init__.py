"""The plants on the bus (docs/plant-contract.md): ``base`` holds the part every plant shares (the
MuJoCo simulator of services.plant_sim too), ``ros2`` and ``franka`` put real robots behind their own
interfaces on it."""
