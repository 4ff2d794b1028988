"""Ask/tell for a library that owns its loop (PyGAD's ``run()``, SB3's ``learn()``).

Such a library calls *us* for scores (a fitness function, an env step). :class:`DrivenStrategy`
runs the library's loop in a worker thread; each time the library wants scores it calls
:meth:`DrivenStrategy.request` with its candidates, which hands them to the tuning loop's
``ask()`` and blocks until ``tell()`` brings their scores back. So the library runs
unchanged, through its public API, and the one loop of :mod:`optimizers.tuning` does the
flying, the history, the resume and the outputs.

Determinism: the library thread only runs while the loop waits for it (the two hand a
single token back and forth), so its computations happen in the same order whatever the
timing, and a replay that tells the recorded scores walks the library through the same
states.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

import numpy as np


class _Stop(BaseException):
    """Raised inside the library's thread to end its loop (the tuning loop is done)."""


class DrivenStrategy:
    """Base class: subclasses implement :meth:`drive`, which runs the library's loop and calls
    :meth:`request` whenever the library needs scores.

    Args:
        name: the method's name, for error messages.
    """

    extra_rounds = 0

    def __init__(self, name: str):
        self.name = name
        self._to_loop: queue.Queue = queue.Queue()
        self._to_library: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._pending: np.ndarray | None = None
        self._closed = False

    # ---- library side (worker thread)
    def drive(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def request(self, candidates: Any) -> np.ndarray:
        """Called by the library: hand ``candidates (P, dim)`` to the loop, return their scores."""
        self._to_loop.put(("ask", np.array(candidates, dtype=np.float64)))
        kind, value = self._to_library.get()
        if kind == "stop":
            raise _Stop()
        return value

    def _main(self) -> None:
        try:
            self.drive()
        except _Stop:
            return
        except BaseException as exc:  # handed to the loop, raised there
            self._to_loop.put(("error", exc))
            return
        self._to_loop.put(("done", None))

    # ---- loop side
    def ask(self) -> np.ndarray:
        if self._pending is not None:
            return self._pending.copy()
        if self._closed:
            raise RuntimeError(f"{self.name}: the strategy is closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self._main, name=f"{self.name}-library", daemon=True)
            self._thread.start()
        kind, value = self._to_loop.get()
        if kind == "error":
            raise value
        if kind == "done":
            raise RuntimeError(f"{self.name} ended its loop before the run's budget was spent")
        self._pending = value
        return value.copy()

    def tell(self, candidates: Any, scores: Any) -> None:
        if self._pending is None:
            raise RuntimeError(f"{self.name}: tell() without a pending ask()")
        if not np.array_equal(np.asarray(candidates, dtype=np.float64), self._pending):
            raise ValueError(f"{self.name}: tell() got candidates other than the ones asked")
        self._pending = None
        self._to_library.put(("scores", np.array(scores, dtype=np.float64)))

    def close(self, timeout: float = 60.0) -> None:
        """Let the library finish what it does with the last scores, then stop its thread."""
        if self._closed:
            return
        self._closed = True
        thread = self._thread
        if thread is None:
            return
        self._to_library.put(("stop", None))  # ends a further request at once
        thread.join(timeout)
