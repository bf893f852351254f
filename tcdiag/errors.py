"""Typed errors. Each says what was wrong, where, and what to do.

What to do often means another value of an option. The domain code names an option by its
keyword (:func:`option`); printed as it is (``str(e)``), the error says the keyword
(``fmt=...``, ``strict=True``); the command line prints it with its own flags instead
(``--format``, ``--strict``: ``e.text(FLAGS)``, the table of tcdiag.cli). The flags are the CLI's
alone."""

_MARK = "\x1f"  # an ASCII unit separator: in no message, no file name, and str.splitlines keeps it


def option(name: str, value: str | None = None) -> str:
    """An option named in a message: ``name`` (a keyword of tcdiag's calls) and, for the library's
    reading, the value to pass (``option("strict", "True")`` reads ``strict=True``, on the command
    line ``--strict``)."""
    return f"{_MARK}{name}{_MARK}{value or ''}{_MARK}"


def render(text: str, flags: dict | None = None) -> str:
    """``text`` with each :func:`option` spelled as its flag in ``flags`` (name -> flag), else as the
    keyword (``name=value``, or ``name`` without a value)."""
    parts = text.split(_MARK)
    if len(parts) < 4:
        return text
    out = [parts[0]]
    for i in range(1, len(parts) - 2, 3):
        name, value, rest = parts[i], parts[i + 1], parts[i + 2]
        out.append((flags or {}).get(name) or (f"{name}={value}" if value else name))
        out.append(rest)
    return "".join(out)


class TcdiagError(Exception):
    """Base class of every error tcdiag raises on purpose."""

    def __str__(self) -> str:
        return render(super().__str__())

    def text(self, flags: dict | None = None) -> str:
        """The message with the options it names spelled as ``flags`` says (see :func:`render`)."""
        return render(super().__str__(), flags)


class GeometryError(TcdiagError, ValueError):
    """A converter geometry is incomplete or out of its physical range."""


class IndeterminateModeError(TcdiagError, ValueError):
    """The knowns do not determine the converter's operating point."""


class CaptureFormatError(TcdiagError, ValueError):
    """A capture file cannot be read (unknown format, corrupt, or bad lines when reading strictly)."""


class DBCError(TcdiagError, ValueError):
    """A DBC file cannot be loaded or does not define what is needed."""


class MissingSignalError(TcdiagError, KeyError):
    """A signal needed by a computation is absent from the decoded capture."""
