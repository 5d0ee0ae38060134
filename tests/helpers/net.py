"""Loopback networking helpers for tests: the plugin's free-port finder under its test name."""

from bridge.pytest_plugin import free_loopback_port as free_port

__all__ = ["free_port"]
