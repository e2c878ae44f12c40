"""Ctrl-C while a study CLI imports its modules (torch and the library take seconds): one line, no
traceback. The standard library only, so that the CLIs install it before their heavy imports; once
those are done :func:`interrupts_as_keyboard_interrupt` gives Ctrl-C back to the CLI's own handling
(KeyboardInterrupt, reported in one line by ``main``, which cleans up and says where to resume)."""
from __future__ import annotations

import signal
import sys


def interrupts_quietly(name: str) -> None:
    """Until :func:`interrupts_as_keyboard_interrupt`: SIGINT prints ``<name>: error: interrupted``
    and exits with status 2, as an interrupt during the CLI's parsing does (nothing is written yet)."""
    def handler(signum, frame):
        sys.stderr.write(f"{name}: error: interrupted\n")
        sys.stderr.flush()
        raise SystemExit(2)
    try:
        signal.signal(signal.SIGINT, handler)
    except (ValueError, OSError):   # not the main thread
        pass


def interrupts_as_keyboard_interrupt() -> None:
    """SIGINT raises KeyboardInterrupt again (Python's default)."""
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    except (ValueError, OSError):   # not the main thread
        pass
