"""Typed exceptions of the clbvh engine.

Every problem a caller can cause is a subclass of :class:`ClbvhError`; the HTTP layer maps
each class to one status code (see ``service/app.py``), so a new error kind needs no new
``except`` anywhere else.
"""

from __future__ import annotations


class KindedError(Exception):
    """An error with a stable ``kind``, a message and details: the shape of every JSON error
    body. The engine's errors and the HTTP layer's own both take it."""

    #: Stable machine-readable kind, used in JSON error bodies and metrics labels.
    kind = "error"

    def __init__(self, message: str, **details: object) -> None:
        super().__init__(message)
        self.message = message
        self.details = details

    def to_dict(self) -> dict[str, object]:
        return {"error": self.kind, "message": self.message, **self.details}


class ClbvhError(KindedError):
    """Base of every error the engine and the input layer raise on purpose."""


class MeshError(ClbvhError, ValueError):
    """The mesh cannot be built: unreadable, malformed or out of range."""

    kind = "invalid_mesh"


class UnreadableMesh(MeshError):
    """The bytes are not a mesh in the given (or detected) format."""

    kind = "unreadable_mesh"


class UnsupportedFormat(MeshError):
    """The format is not one clbvh reads."""

    kind = "unsupported_format"


class EmptyMesh(MeshError):
    """No triangles (after dropping invalid ones, if that was asked for)."""

    kind = "empty_mesh"


class NonFiniteCoordinates(MeshError):
    """NaN or infinite vertex coordinates."""

    kind = "non_finite_coordinates"


class CoordinateOutOfRange(MeshError):
    """Finite coordinates beyond the supported range (``coordinates.MAX_ABS_COORDINATE``)."""

    kind = "coordinate_out_of_range"


class IndexOutOfRange(MeshError):
    """A face refers to a vertex that does not exist."""

    kind = "index_out_of_range"


class MeshTooLarge(MeshError):
    """More triangles than the configured limit."""

    kind = "mesh_too_large"


class OptionError(ClbvhError, ValueError):
    """A build option has a value outside its documented domain."""

    kind = "invalid_option"


class DeviceError(ClbvhError, RuntimeError):
    """An OpenCL device failed (program build, resources, kernel error)."""

    kind = "device_error"
