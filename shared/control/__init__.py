"""The controller: settings, gains, uncertainty bounds, the kappa tuner, the guarantee, feasibility, the
laws, and the identification of a model's parameters."""
