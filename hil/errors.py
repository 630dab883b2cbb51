"""One error tree for the whole bench. Numerical trouble in the hot path is a value, not one of these.

The base (HilError, ConfigError, ModelFileError, LogError) lives in ``controller.errors`` so
the pure packages can raise it without importing hil; the same classes are re-exported here.
"""

from controller.errors import ConfigError, HilError, LogError, ModelFileError

__all__ = ["ConfigError", "HilError", "LogError", "ModelFileError", "ProtocolError", "TransportError"]


class ProtocolError(HilError):
    """A CAN frame was rejected; ``kind`` says why (a RejectKind or its name)."""

    def __init__(self, kind: object, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class TransportError(HilError):
    """The bus could not be opened or used."""
