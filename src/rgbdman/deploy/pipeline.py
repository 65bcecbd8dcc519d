"""Frames in bursts: the next frame is read and prepared while the current one is inferred.

:func:`prefetch` runs a function over the items in a background thread, at most ``ahead``
results ahead of the consumer, and yields the results in input order. ``rgbdman detect``
(decoding and projection ahead of inference) and :meth:`rgbdman.deploy.predictor.Predictor.predict_many`
use it. The stages overlap because the work that matters releases the GIL: image decoding
(OpenCV, Pillow), the numpy projection and the inference runtimes (PyTorch, ONNX Runtime,
OpenVINO).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Generator, Iterable
from typing import TypeVar

from rgbdman.errors import ConfigError

T = TypeVar("T")
R = TypeVar("R")

_END = object()


class _Failure:
    """An exception raised by the worker for one item, re-raised where the consumer reaches that item."""

    def __init__(self, error: BaseException) -> None:
        self.error = error


def prefetch(fn: Callable[[T], R], items: Iterable[T], *, ahead: int = 2) -> Generator[R, None, None]:
    """``fn(item)`` for each item, computed in a background thread at most ``ahead`` items ahead; in order.

    An exception of ``fn`` is raised by this iterator at that item (the items before it are
    yielded first); the worker then stops. Closing the iterator early (``break``, an error in
    the consumer) stops the worker too: it computes at most ``ahead + 1`` items that are not used.

    Example:
        >>> list(prefetch(lambda x: x * x, range(5)))
        [0, 1, 4, 9, 16]
        >>> it = prefetch(lambda x: 10 // x, [5, 2, 0, 1])
        >>> next(it), next(it)
        (2, 5)
        >>> next(it)
        Traceback (most recent call last):
        ...
        ZeroDivisionError: integer division or modulo by zero
    """
    if ahead < 1:
        raise ConfigError(f"ahead must be >= 1, got {ahead}")
    results: queue.Queue[object] = queue.Queue(maxsize=ahead)
    stop = threading.Event()

    def put(value: object) -> bool:
        while not stop.is_set():
            try:
                results.put(value, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                if stop.is_set() or not put(fn(item)):
                    return
        except BaseException as e:  # handed to the consumer, raised there
            put(_Failure(e))
            return
        put(_END)

    worker = threading.Thread(target=work, name="rgbdman-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            value = results.get()
            if value is _END:
                return
            if isinstance(value, _Failure):
                raise value.error
            yield value  # type: ignore[misc]
    finally:
        stop.set()
        worker.join()
