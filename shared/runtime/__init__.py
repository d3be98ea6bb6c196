"""Running a controller: reference trajectories and motions, the deployment spec, the control cycle,
and the plant's command gate and torque guard."""
