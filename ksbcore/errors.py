"""Exceptions raised at ksbcore's public boundary.

Per-object problems are never exceptions: they are bits in the ``flags``
column (see :mod:`ksbcore.flags`).  Exceptions are for bad arguments and bad
files, and their message is one line that names the file and the problem, so
the CLI and the dashboard can show it as it is.  Each class also derives from
the matching builtin, so callers may catch either.
"""


class KsbcoreError(Exception):
    """Base class of every error ksbcore raises on purpose."""


class DataError(KsbcoreError, ValueError):
    """Input data (a file, a table, an array) is missing, corrupt or invalid."""


class FitError(KsbcoreError, ValueError):
    """A fit cannot be made, e.g. fewer stars than polynomial terms."""


class OutputError(KsbcoreError, ValueError):
    """An output path would destroy something (an input, a non-regular file,
    an existing file without ``overwrite``) or is locked by another run."""
