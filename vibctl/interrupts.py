"""Ctrl-C that reaches the command whatever code it arrives in.

CasADi runs much of a command in C++ (building, generating and compiling functions, evaluating
them); an interrupt that arrives there may come back as a ``RuntimeError`` or ``SystemError``
carrying ``KeyboardInterrupt`` in its text, or be swallowed by CasADi or by a caller that
catches ``Exception`` (a native build falling back to interpreted code, a controller failure
counted by the simulator).  The command line therefore installs :func:`sigint_handler`, which
notes the interrupt before raising ``KeyboardInterrupt``; the sample loop and the staged output
(:class:`vibctl.io.StagedOutput`) call :func:`check` after such code has returned, so a run whose
interrupt was swallowed still ends as interrupted and writes nothing.

Imports nothing of vibctl (bottom layer).  Outside the command line (no handler installed) the
note is never set and :func:`check` does nothing.
"""
from __future__ import annotations

import signal
import threading

__all__ = ["interrupted", "check", "sigint_handler", "install", "restore"]

_STATE = {"interrupted": False}


def interrupted() -> bool:
    """Whether a Ctrl-C arrived since :func:`install`."""
    return _STATE["interrupted"]


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a Ctrl-C arrived since :func:`install` (even one swallowed since)."""
    if _STATE["interrupted"]:
        raise KeyboardInterrupt


def sigint_handler(signum, frame) -> None:
    """The SIGINT handler of the command line: note the interrupt, then raise ``KeyboardInterrupt``."""
    _STATE["interrupted"] = True
    raise KeyboardInterrupt


def install():
    """Clear the note and install :func:`sigint_handler` (main thread only); returns the previous
    handler for :func:`restore` (None where none was installed)."""
    _STATE["interrupted"] = False
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, sigint_handler)


def restore(previous) -> None:
    """Put back the handler :func:`install` replaced (the note stays for the caller to read)."""
    if previous is not None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, previous)
