"""Adapters that turn simulators into lanet clients (each needs its simulator installed)."""
