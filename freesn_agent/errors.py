"""Exceptions shared by the whole runtime.

``ConfigError`` is a *user's* mistake (bad config, scenario or data file, bad argument): the CLI
prints its message on one line and exits with status 2.  Errors caused by a *peer* (a bad datagram)
live in :mod:`protocol` and are counted and dropped, never raised out of a service.
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A user-supplied file, field or argument is invalid; the message names it."""
