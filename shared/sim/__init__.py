"""The simulated robot: the MuJoCo plant, its MJCF, and closed-loop simulation of a scenario; the only
part of shared/ that imports mujoco."""
