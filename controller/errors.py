"""The base of the bench's error tree, in the pure packages' own namespace.

controller/, plant_emulator/ (models) and offline_training/ import nothing from hil/, yet
raise the errors the CLI turns into exit 2; so the errors they raise live here, and
``hil.errors`` builds the rest of the tree (ProtocolError, TransportError, ...) on them.
Import them from ``hil.errors`` inside hil/ and from here inside the pure packages: they are
the same classes.
"""


class HilError(Exception):
    """Base of every error the bench raises on purpose."""


class ConfigError(HilError):
    """A setting is missing, unknown or out of range; raised before anything moves."""


class ModelFileError(ConfigError):
    """A model file is unreadable, of an unknown version, or inconsistent."""


class LogError(HilError):
    """A log file is unreadable, truncated, or of an unknown schema version."""
