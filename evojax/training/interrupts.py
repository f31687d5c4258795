"""SIGINT (Ctrl-C) and SIGTERM (what schedulers send before killing) during training.

Python's own SIGINT handler raises KeyboardInterrupt wherever the main thread happens to be: inside
orbax's save of the interrupt checkpoint (a second Ctrl-C then aborts that save, leaving only a
`N.orbax-checkpoint-tmp` directory: nothing to resume from), or inside a callback whose exceptions
Python ignores (`Exception ignored in: _xla_gc_callback`: the Ctrl-C is lost and training goes on).
SIGTERM's default action ends the process without any checkpoint.

`StopSignals`, installed for the duration of `Trainer.run`, replaces both handlers with one that
only records the signal. The loop reads it at each step boundary (`check`, which raises
`Interrupted`), saves a checkpoint and exits with status 128 + the signal number: 130 for SIGINT,
143 for SIGTERM. Further signals never interrupt anything: they print what the run is finishing
first (`finishing(...)` names it: the checkpoint, the final/ export). SIGQUIT (Ctrl-\\) or SIGKILL
still end the process at once, without a checkpoint. The previous handlers are restored on exit.

A process of a multi-process group keeps `evojax.distributed.exit_on_interrupt` (a checkpoint needs
every process, so an interrupted one exits at once); `StopSignals(enabled=False)` installs nothing.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """Raised at a step boundary after SIGINT or SIGTERM; `signum` is the signal."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def exit_status(exc: BaseException) -> int:
    """128 + the signal of an `Interrupted`; 130 (SIGINT) for any other KeyboardInterrupt."""
    return 128 + getattr(exc, "signum", int(signal.SIGINT))


def signal_name(exc: BaseException) -> str:
    """'SIGINT' / 'SIGTERM': the signal `exit_status` counts."""
    return signal.Signals(exit_status(exc) - 128).name


def _say(message: str) -> None:
    """Straight to fd 2: a handler that prints through sys.stderr can re-enter its buffer."""
    with contextlib.suppress(OSError):
        os.write(2, (message + "\n").encode())


class StopSignals:
    """Context manager: SIGINT/SIGTERM set `signum` instead of raising (main thread only; elsewhere,
    or with `enabled=False`, nothing is installed and KeyboardInterrupt behaves as usual)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.signum: int | None = None
        self._finishing: str | None = None  # what a `finishing` block is doing
        self._old: dict = {}

    def __enter__(self) -> StopSignals:
        if self.enabled and threading.current_thread() is threading.main_thread():
            for s in SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._old.items():
            signal.signal(s, handler)
        self._old.clear()

    def _handle(self, signum, frame) -> None:
        name, first = signal.Signals(signum).name, self.signum is None
        if first:
            self.signum = signum
        if self._finishing is not None:
            _say(
                f"\n{name}: finishing {self._finishing} first, then exit status "
                f"{self.exit_code} (Ctrl-\\ or SIGKILL ends the process without it)"
            )
        elif first:
            _say(
                f"\n{name}: stopping at the next step boundary to save a checkpoint "
                f"(exit status {self.exit_code})"
            )
        else:
            _say(
                f"\n{name} again: already stopping; the step in progress ends, then the checkpoint "
                "is saved (Ctrl-\\ or SIGKILL ends the process without it)"
            )

    @property
    def name(self) -> str | None:
        """'SIGINT' / 'SIGTERM' once one has come."""
        return None if self.signum is None else signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """128 + the signal received (0 when none was)."""
        return 0 if self.signum is None else 128 + self.signum

    def check(self) -> None:
        """At a step boundary: raises `Interrupted` once a signal has come."""
        if self.signum is not None:
            raise Interrupted(self.signum)

    @contextlib.contextmanager
    def finishing(self, what: str):
        """A block that signals must not cut short (a checkpoint save, the final/ export)."""
        before, self._finishing = self._finishing, what
        try:
            yield
        finally:
            self._finishing = before
