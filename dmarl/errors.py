"""Error hierarchy for dmarl.

Library code raises a ``DmarlError`` subclass whose message says what was found and
what was expected; only the CLI catches them, prints one line and exits non-zero.
Imports: nothing but the standard library.
"""

from __future__ import annotations


class DmarlError(Exception):
    """Base class of every error dmarl reports to a user."""


class ConfigError(DmarlError):
    """A config value, key, preset or TOML file is wrong."""


class RecordingError(DmarlError):
    """A recording is missing, not MCAP, truncated, of an unknown schema, or not dmarl's."""


class RecordingExists(RecordingError):
    """A new recording's path is taken (recordings are never overwritten)."""


class CheckpointError(DmarlError):
    """A policy checkpoint is missing, corrupt, or does not fit the mission."""


class LinkError(DmarlError):
    """A drone link failed or refused a command."""


class SafetyViolation(LinkError):
    """The safety layer refused a command (geofence, altitude, speed, battery, watchdog)."""


class DroneLost(LinkError):
    """A drone's remote agent stopped answering, or came back with its drone landed: the
    mission goes on with the other drones (only remote links raise it)."""


class ReconstructionError(DmarlError):
    """A reconstruction could not be built from a recording."""


class CacheError(DmarlError):
    """The view store's folder cannot be used, or a DMARL_CACHE* setting is bad."""
