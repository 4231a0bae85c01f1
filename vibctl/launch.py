"""The ``vibctl`` command's start: Ctrl-C noted from the first moment, then the command line loaded and run.

Loading the command line (:mod:`vibctl.cli`, which loads numpy and, for most commands, CasADi) takes
a noticeable fraction of a second.  A Ctrl-C in that time used to be lost where it arrived inside one
of importlib's callbacks (Python prints such an exception as "Exception ignored" and goes on), and the
command then ran to the end.  :func:`main` installs :func:`vibctl.interrupts.sigint_handler` first,
so the interrupt is noted wherever it arrives, keeps such a swallowed ``KeyboardInterrupt`` off the
terminal, and ends an interrupted start with the command's own status 130 and one line.
"""
from __future__ import annotations

import os
import sys

from vibctl import interrupts

__all__ = ["main"]


def _interrupted() -> None:
    print("vibctl: interrupted", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(130)  # as vibctl.cli.console_main after Ctrl-C


def main() -> None:
    """Load the command line with Ctrl-C noted, then run it (:func:`vibctl.cli.console_main`)."""
    interrupts.install()
    default_hook = sys.unraisablehook

    def hook(unraisable):  # a Ctrl-C raised inside a callback while modules load: noted, not printed
        if not (isinstance(unraisable.exc_type, type) and issubclass(unraisable.exc_type, KeyboardInterrupt)):
            default_hook(unraisable)

    sys.unraisablehook = hook
    try:
        from vibctl.cli import console_main
    except KeyboardInterrupt:
        _interrupted()
    finally:
        sys.unraisablehook = default_hook
    if interrupts.interrupted():
        _interrupted()
    console_main()
