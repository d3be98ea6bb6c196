"""The robot model: module libraries and their loaders, assemblies, the kinematic and dynamic model, its
URDF and Timor forms, the linear parameters, and the spec of a simulated plant's model error."""
