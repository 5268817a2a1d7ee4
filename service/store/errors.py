"""The models store's errors: each names what went wrong for the operator (service/errors.py maps
them to HTTP status and gRPC code)."""
from __future__ import annotations

class StoreError(Exception):
    """Base class of the models store's errors; the message is meant for the operator."""


class MapNotFound(StoreError):
    """No map of that name (or the name is not a valid map name)."""


class VersionNotFound(StoreError):
    """The map exists but has no such version."""


class VersionNotReady(StoreError):
    """The version (or, for "latest", any version of the map) has not finished training."""


class InvalidUpload(StoreError):
    """A map upload was refused (bad name, bad image, too few images, bad place names); nothing was stored."""


class InvalidParameters(StoreError):
    """A training request names an unknown technique or parameters its constructor rejects."""


class VersionConflict(StoreError):
    """The operation conflicts with the version's state: it is ready (immutable) or being trained."""
