"""Recordings of the cell for the Rerun viewer: ``rgbdman view``, ``detect --rerun``, ``pick-eval --rerun``.

* :mod:`rgbdman.view.recorder`: the entity tree (paths, frames, units; docs/view.md) and how each
  thing is logged (:class:`~rgbdman.view.recorder.Recorder`);
* :mod:`rgbdman.view.sources`: what a capture, a calibration, a dataset and a ``detections.json`` show
  (:func:`~rgbdman.view.sources.view_path`).

rerun-sdk is the ``view`` extra (``pip install 'rgbdman[view]'``). This module does not import it;
the two above do, and no module outside this package imports them at import time: the pipeline,
``rgbdman detect`` and ``rgbdman pick-eval`` run without it and import it only when asked to record.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from rgbdman.errors import ConfigError
from rgbdman.files import PathLike

if TYPE_CHECKING:
    from rgbdman.view.recorder import Recorder

#: what the error says when rerun-sdk is absent
INSTALL_HINT = "pip install 'rgbdman[view]'"


def require_rerun(what: str) -> None:
    """Raise a :class:`~rgbdman.errors.ConfigError` naming ``what`` and the extra when rerun-sdk is absent."""
    try:
        import rerun  # noqa: F401
    except ModuleNotFoundError:
        raise ConfigError(f"{what} needs the rerun-sdk package ({INSTALL_HINT})") from None


@contextmanager
def recording(
    out: PathLike | None,
    *,
    what: str,
    spawn: bool = False,
    serve_web: bool = False,
    host: str = "127.0.0.1",
    grpc_port: int = 9876,
    web_port: int = 9090,
) -> Iterator[Recorder | None]:
    """A :class:`~rgbdman.view.recorder.Recorder` to ``out`` (an ``.rrd`` file), a spawned viewer and/or
    a web viewer; None when asked for none of them (then rerun is never imported).

    The file is written to a temporary sibling and renamed onto ``out`` when the block ends
    without an error (a failed run leaves no half recording).

    Raises:
        ConfigError: rerun-sdk is not installed (the message names ``what`` and the extra),
            or ``spawn`` without a display.
    """
    if out is None and not spawn and not serve_web:
        yield None
        return
    require_rerun(what)
    from rgbdman.view.recorder import Recorder

    recorder = Recorder.open(out, spawn=spawn, serve_web=serve_web, host=host, grpc_port=grpc_port, web_port=web_port)
    try:
        yield recorder
    except BaseException:
        recorder.abort()
        raise
    recorder.close()
