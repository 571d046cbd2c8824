"""The one error hierarchy of the numeric core; the service maps it to HTTP (InvalidMeshError -> 422)."""


class ShapeError(Exception):
    """Base class: a shape could not be described. ``message`` is meant for a person to read."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidMeshError(ShapeError):
    """The input is not a usable mesh: unreadable, empty, non-finite, too small, too few usable descriptors."""


class SpectrumError(ShapeError):
    """The Laplace-Beltrami eigenproblem could not be solved, even after shifted retries."""
