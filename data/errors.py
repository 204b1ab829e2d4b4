"""The error every data source raises for bad data of one sample, and the ``on_error`` policy names."""

from __future__ import annotations

ON_ERROR = ("raise", "skip")
"""``on_error`` values: ``raise`` the :class:`SampleDataError`, or ``skip`` the sample with a logged warning."""


class SampleDataError(ValueError):
    """Bad data of one sample: a truncated or corrupt file, a missing image, a non-finite pose, an unknown class.

    The message names the file and the sample; ``path`` and ``sample`` carry them too (None where unknown).
    """

    def __init__(self, message: str, path: object = None, sample: str | None = None) -> None:
        super().__init__(message)
        self.path = None if path is None else str(path)
        self.sample = sample


def check_on_error(on_error: str) -> str:
    """``on_error`` if it is one of :data:`ON_ERROR`, else ValueError."""
    if on_error not in ON_ERROR:
        raise ValueError(f"on_error: expected one of {', '.join(ON_ERROR)}, got {on_error!r}")
    return on_error
