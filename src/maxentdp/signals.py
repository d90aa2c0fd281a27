"""How a run stops on a signal: SIGINT, SIGTERM and SIGHUP are recorded by :class:`StopSignals` and acted on by
the trainer at its next step boundary, after a checkpoint (:class:`Interrupted`, exit status
:data:`EXIT_INTERRUPTED`)."""

from __future__ import annotations

import signal
import threading

EXIT_INTERRUPTED = 130  # documented: a signal stopped the run after a checkpoint was written


class Interrupted(KeyboardInterrupt):
    """A signal stopped the run after a checkpoint. A KeyboardInterrupt, so that a host that trains from
    Python (pytest, Jupyter) sees the interrupt it sent as one."""

    def __init__(self, signum: int, step: int, abandoned_eval: bool = False):
        self.signum, self.step, self.abandoned_eval = signum, step, abandoned_eval
        super().__init__(f"stopped by signal {signum} at step {step}")


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP (a closed terminal) while a run trains: recorded, not raised, so that the
    trainer stops at its next step boundary (or abandons an evaluation) after a checkpoint. A second SIGINT
    before then raises KeyboardInterrupt at once, without that checkpoint (the older one on disk remains).
    Installed in the main thread only (Python delivers signals there); the previous handlers come back on
    exit."""

    SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def _on_signal(self, signum, frame):
        if signum == signal.SIGINT and self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._on_signal) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}
