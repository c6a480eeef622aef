"""One exception family for the core: every error a user can cause is a :class:`FurutaError`."""
from __future__ import annotations


class FurutaError(Exception):
    """Base class of every error raised by :mod:`furuta_model` on bad input or bad data."""


class InvalidInputError(FurutaError, ValueError):
    """An argument is out of range, malformed or inconsistent; the message names the argument."""


class DataError(FurutaError):
    """Measured data (a bag, a CSV, a parameter file) is missing, corrupt or unusable.

    The message names the source (bag, topic, time) and says what to do.
    """


class ConfigError(FurutaError, ValueError):
    """A configuration file or option is invalid."""
