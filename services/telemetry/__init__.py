"""Telemetry I/O out of the pure core: MCAP recordings and the Foxglove live view's channels."""
