"""Typed errors. Each says what was wrong, where, and what to do."""


class TcdiagError(Exception):
    """Base class of every error tcdiag raises on purpose."""


class GeometryError(TcdiagError, ValueError):
    """A converter geometry is incomplete or out of its physical range."""


class IndeterminateModeError(TcdiagError, ValueError):
    """The knowns do not determine the converter's operating point."""


class CaptureFormatError(TcdiagError, ValueError):
    """A capture file cannot be read (unknown format, corrupt, or bad lines under --strict)."""


class DBCError(TcdiagError, ValueError):
    """A DBC file cannot be loaded or does not define what is needed."""


class MissingSignalError(TcdiagError, KeyError):
    """A signal needed by a computation is absent from the decoded capture."""
