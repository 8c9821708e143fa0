"""The one exception base of the project, and the message error every decoder raises."""

from __future__ import annotations

# The exit status of a process stopped by a ConfigError (sysexits.h's EX_CONFIG). It is not 1 so
# that a supervisor can tell "fix the command line" from a crash: the launcher restarts a crash,
# never this, since no restart mends a missing file or a busy port.
EXIT_CONFIG = 78


class BronchovoError(Exception):
    """Base of every error that bronchovo raises on purpose.

    Entry points turn these into one log line and exit status 1; anything else
    is a bug and keeps its traceback.
    """


class ConfigError(BronchovoError):
    """A flag, environment variable or config file that cannot be used."""


class MessageError(BronchovoError):
    """A payload that does not decode to a valid message.

    ``stream`` and ``field`` name where it went wrong, so that a counter or a
    log line can say which publisher sends bad data and what is bad about it.
    """

    def __init__(self, stream: str, field: str, reason: str) -> None:
        self.stream = stream
        self.field = field
        self.reason = reason
        super().__init__(f"{stream}.{field}: {reason}")
