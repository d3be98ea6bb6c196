"""The bus messages and key expressions (no transport: services/bus.py sends them)."""
