"""Errors the session store raises, so callers can tell a bad file from a bug.

All are ``ValueError`` subclasses (like ``hardware.errors``): a broken store or a malformed
record is bad input. They derive from the project's root ``hardware.errors.DeformpamError`` too, which
the CLI turns into ``error: ...`` and exit code 2.
"""

from __future__ import annotations

from hardware.errors import DeformpamError


class SessionStoreError(DeformpamError, ValueError):
    """Base of everything the store refuses; the message says what and where."""


class StoreNotFoundError(SessionStoreError):
    """No store at the given root (and it was opened without ``create``)."""


class StoreLocationError(SessionStoreError):
    """The sessions root cannot hold a store: a file where a folder should be, or a folder that
    cannot be created (read-only parent, no permission)."""


class StoreReadOnlyError(SessionStoreError):
    """The store or its folder cannot be written (read-only file system, permissions). Recording
    needs a writable store; a read-only one can still be listed, shown and exported."""


class SessionBusyError(SessionStoreError):
    """Another live process is recording this session (it holds the session's writer lock)."""


class StoreCorruptError(SessionStoreError):
    """The database file is not a readable deformpam session store."""


class SchemaVersionError(SessionStoreError):
    """The store was written by a newer (or unknown) schema than this code understands."""


class UnknownSessionError(SessionStoreError, KeyError):
    """No session, trial or step with that identity."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class DuplicateError(SessionStoreError):
    """Something with that identity is already recorded and would be overwritten."""


class InvalidRecordError(SessionStoreError):
    """A record that must not be stored: wrong shapes, NaN, indices out of range, ..."""


class BlobError(SessionStoreError):
    """An observation blob that cannot be read; the message names its step."""

    def __init__(self, message: str, key=None, path=None):
        super().__init__(message)
        self.key = key
        self.path = path


class MissingBlobError(BlobError):
    """The step's observation file is gone."""


class CorruptBlobError(BlobError):
    """The step's observation file exists but its bytes or arrays are wrong."""


class CorruptRecordError(SessionStoreError):
    """A row of the database that does not decode into a record (edited or damaged)."""

    def __init__(self, message: str, key=None):
        super().__init__(message)
        self.key = key


class ExportFormatError(SessionStoreError):
    """A folder that is not a readable session export (bad manifest line, damaged or missing state file)."""
