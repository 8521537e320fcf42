"""The project's one error hierarchy. Only `api/` maps these to HTTP statuses; the CLI maps
`InvalidInput` (and its subclasses) to exit code 2."""

from __future__ import annotations


class TunerError(Exception):
    """Base of every error the product raises on purpose."""


class InvalidInput(TunerError):
    """Bad input from a user: names the offending field (dotted path, e.g. ``load.0.force_n``)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)

    def __reduce__(self) -> tuple[type, tuple[str, str]]:  # picklable across processes
        return (type(self), (self.field, self.message))


class NotFound(TunerError):
    """A named thing (scenario preset, job, file) does not exist."""

    def __init__(self, what: str, message: str | None = None) -> None:
        self.what = what
        self.message = message or f"{what} not found"
        super().__init__(self.message)

    def __reduce__(self) -> tuple[type, tuple[str, str]]:  # picklable across processes
        return (type(self), (self.what, self.message))


class Conflict(TunerError):
    """The request is valid but the thing is not in a state that allows it (e.g. no result yet)."""


class SimulationError(TunerError):
    """A simulation could not be built or run (not raised for divergence, which is a metric)."""
