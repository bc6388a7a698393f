"""Errors of the simulator. Imports nothing of ours (the world, robot and sensor modules are
self-contained); the CLI turns these into one line, like `linslam.LinslamError`."""

from __future__ import annotations


class SimError(Exception):
    """Root of every error the simulator raises on purpose."""


class ConfigError(SimError):
    """A world file that is not valid: names the file, the key path and the reason."""
