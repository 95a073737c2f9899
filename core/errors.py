"""The project's one exception hierarchy.

Every error the tool raises on purpose derives from :class:`GcsError`. The CLI turns any
``GcsError`` into one red line and exits with ``exit_code``: 2 for bad input (the user can fix
the command line or a file), 1 for a failure while running.
"""

from __future__ import annotations


class GcsError(Exception):
    """Base of all formation-gcs errors."""

    exit_code: int = 1


class InputError(GcsError):
    """Bad user input: an option, a file, a name. Raised before anything starts."""

    exit_code = 2


class BeyondCapacityError(InputError):
    """A fleet this machine cannot fly safely, not even slowed as far as the governor goes
    (``--force`` refused too). Raised before anything starts."""


class ConfigError(InputError):
    """An invalid configuration value."""


class FormationError(InputError):
    """An unknown formation name or an invalid formation file."""


class AssignmentError(GcsError):
    """Target assignment could not be computed."""


class SolverError(GcsError):
    """A QP solver failed in a way the caller must hear about."""


class SitlError(GcsError):
    """A vehicle backend (ArduPilot SITL or the embedded simulator) failed."""


class VehicleError(GcsError):
    """A vehicle refused a command or misbehaved."""


class VehicleTimeout(VehicleError, TimeoutError):
    """A vehicle did not reach a state within its timeout."""


class TransportError(GcsError):
    """The prediction exchange failed."""


class LogError(GcsError):
    """An MCAP log could not be written or read."""


class LogFormatError(LogError, InputError):
    """A file is not an MCAP log of this tool."""


class LiveViewError(GcsError):
    """The live view (the Foxglove WebSocket server) could not start: its port is taken, say."""
