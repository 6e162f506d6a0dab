"""Typed errors of the perception package.

Every error names the offending value and what was expected. Input errors also
derive from `ValueError` (or `FileNotFoundError` for missing files) so generic
handlers keep working. The package never uses `assert` for input validation.
"""

from __future__ import annotations


class PerceptionError(Exception):
    """Base class of every error raised by `perception`."""


class InvalidFrame(PerceptionError, ValueError):
    """A video frame has the wrong shape, dtype or is empty."""

    def __init__(self, what: str, expected: str, got: object):
        self.what = what
        self.expected = expected
        self.got = got
        super().__init__(f"frame {what}: expected {expected}, got {got}")


class InvalidShape(PerceptionError, ValueError):
    """A tensor has the wrong shape."""

    def __init__(self, name: str, expected: str, got: tuple[int, ...]):
        self.name = name
        self.expected = expected
        self.got = got
        super().__init__(f"{name}: expected shape {expected}, got {tuple(got)}")


class InvalidConfig(PerceptionError, ValueError):
    """A configuration field is outside its admissible range."""

    def __init__(self, field: str, value: object, expected: str):
        self.field = field
        self.value = value
        self.expected = expected
        super().__init__(f"config field {field!r} = {value!r}: expected {expected}")


class ConfigMismatch(PerceptionError, ValueError):
    """A config differs from the one a run was started with (resuming `last.pt`)."""

    def __init__(self, field: str, stored: object, given: object):
        self.field = field
        self.stored = stored
        self.given = given
        super().__init__(
            f"config field {field!r} differs from the run being resumed: "
            f"stored {stored!r}, given {given!r}"
        )


class ConfigFileError(PerceptionError, ValueError):
    """A config file (`--config`) cannot be read or is not a JSON object."""

    def __init__(self, path: object, reason: str):
        self.path = path
        self.reason = reason
        super().__init__(f"config file {str(path)!r}: {reason}")


class WeightsNotFound(PerceptionError, FileNotFoundError):
    """A local weights directory or checkpoint is missing or unreadable."""

    def __init__(self, path: object, looked_for: str):
        self.path = path
        self.looked_for = looked_for
        super().__init__(f"no usable weights at {str(path)!r}: looked for {looked_for}")


class DatasetError(PerceptionError, ValueError):
    """A data set directory or label file does not follow the SurgAtt-1.16M layout."""


class CorruptedImage(PerceptionError, ValueError):
    """An image file could not be decoded."""

    def __init__(self, path: object):
        self.path = path
        super().__init__(f"could not decode image {str(path)!r} (empty, truncated or not an image)")
