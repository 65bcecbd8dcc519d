"""rgbdman's errors: one base, five kinds.

Every error rgbdman raises on purpose is an :class:`RgbdmanError`, so a caller (the CLI, the
HTTP service, a user's script) tells "bad input or settings, said clearly" from a bug with one
``except``. The base is not a ``ValueError``: a ``ValueError`` out of rgbdman is a bug (or a
library's complaint rgbdman did not expect), and is not answered as bad input. Only
``rgbdman.cli.main`` (exit status 2) and the HTTP service (4xx) turn them into answers.

* :class:`DataError`: a file or folder is bad; names it and the problem.
* :class:`InputError`: an in-memory input (an array, a camera, a transform) is bad; names the argument.
* :class:`ConfigError`: a setting is unknown or out of range; names it (and the closest valid one).
* :class:`CalibrationError`: calibration cannot be done with this input (too few usable pairs, ...).
* :class:`DeviceError`: a sensor cannot be used (none connected, a grab failed); names it and what to check.

Example:
    >>> try:
    ...     raise DataError("capture/calibration.json", "missing field 'K'")
    ... except RgbdmanError as e:
    ...     print(e)
    capture/calibration.json: missing field 'K'
"""

from __future__ import annotations

import os
from pathlib import Path


class RgbdmanError(Exception):
    """Base of every error rgbdman raises on purpose (bad input or settings, not a bug)."""


class DataError(RgbdmanError):
    """Bad input: names the offending file and what is wrong with it.

    Example:
        >>> print(DataError("capture/calibration.json", "missing field 'K'"))
        capture/calibration.json: missing field 'K'
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class InputError(RgbdmanError):
    """A frame :meth:`rgbdman.deploy.predictor.Predictor.predict` cannot use; ``argument`` names the input at fault.

    ``argument`` is ``"rgb"``, ``"cloud"``, ``"depth"`` or None (the combination, not one
    input). The HTTP service reports it as the multipart field.
    """

    def __init__(self, argument: str | None, message: str) -> None:
        super().__init__(message)
        self.argument = argument


class ConfigError(RgbdmanError):
    """A setting that does not exist or cannot be used; the message names it."""


class CalibrationError(RgbdmanError):
    """Calibration cannot be done with this input (too few usable pairs, degenerate poses, ...)."""


class DeviceError(RgbdmanError):
    """A sensor cannot be used: none is connected (or none with the serial asked for), a grab fails, a stream
    does not start; the message names the sensor and what to check. A missing driver package is a
    :class:`ConfigError` with its ``pip install`` line."""
