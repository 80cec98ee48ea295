"""Futures completed in a fixed order, whatever order their results arrive in (the streaming path's delivery)."""

from __future__ import annotations

import threading
from concurrent.futures import Future
from typing import NamedTuple

__all__ = ["OrderedDelivery", "Ticket"]


class Ticket(NamedTuple):
    number: int  # its place in the delivery order
    future: Future


class OrderedDelivery:
    """Completes futures in the order their tickets were drawn, whatever order their results arrive in."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._drawn = 0
        self._next = 0
        self._ready: dict[int, tuple[Future, object, BaseException | None]] = {}
        self._delivering = False  # one thread at a time completes futures, so callbacks run in order
        self.last: Future | None = None  # the latest ticket's: the last to complete

    def ticket(self) -> Ticket:
        """The next place in the order, with its future (running: a caller's cancel() returns False)."""
        future: Future = Future()
        future.set_running_or_notify_cancel()
        with self._lock:
            self._drawn += 1
            self.last = future
            return Ticket(self._drawn - 1, future)

    @property
    def pending(self) -> int:
        """Tickets drawn whose future is not completed yet."""
        with self._lock:
            return self._drawn - self._next

    def put(self, ticket: Ticket, value: object = None, error: BaseException | None = None) -> None:
        """Fill ``ticket``; complete, in this thread, every future that is now due (unless another thread
        is completing them: it takes this one too)."""
        with self._lock:
            self._ready[ticket.number] = (ticket.future, value, error)
            if self._delivering:
                return
            self._delivering = True
        raised = None
        while True:
            with self._lock:
                item = self._ready.pop(self._next, None)
                if item is None:
                    self._delivering = False
                    break
                self._next += 1
            future, value, error = item
            try:  # outside the lock: the callbacks may take a while
                if error is not None:
                    future.set_exception(error)
                else:
                    future.set_result(value)
            except BaseException as callback_error:  # a callback's SystemExit: the later frames still come
                raised = raised or callback_error
        if raised is not None:
            raise raised
