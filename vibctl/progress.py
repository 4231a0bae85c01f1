"""Progress on stderr for long commands (``compare``, ``bench``, ``sweep``), via tqdm.

Quiet when stderr is not a terminal (logs and pipes stay clean) or when asked.
"""
from __future__ import annotations

import sys
from typing import Iterable, Iterator, TypeVar

__all__ = ["progress", "progress_bar", "progress_enabled"]

T = TypeVar("T")


def progress_enabled(quiet: bool = False, stream=None) -> bool:
    """Whether progress is shown: not ``quiet`` and the stream (default stderr) is a terminal."""
    stream = sys.stderr if stream is None else stream
    return not quiet and bool(getattr(stream, "isatty", lambda: False)())


def progress(items: Iterable[T], desc: str = "", total: int | None = None, quiet: bool = False,
             stream=None, label=str) -> Iterator[T]:
    """Iterate over ``items`` showing a progress bar (item label, count, elapsed and remaining time).

    Parameters
    ----------
    items : what to iterate over; each item's ``str`` is shown as the current step.
    desc : label of the bar (e.g. the command).
    total : number of items when ``items`` has no ``len``.
    quiet : never show anything.
    stream : where to draw (default ``sys.stderr``); nothing is drawn unless it is a terminal.
    label : item -> text shown as the current step (default ``str``).

    Yields
    ------
    the items, unchanged.

    Examples
    --------
    >>> list(progress([1, 2, 3], desc="demo"))  # stderr is not a terminal here: silent
    [1, 2, 3]
    """
    stream = sys.stderr if stream is None else stream
    if not progress_enabled(quiet, stream):
        yield from items
        return
    from tqdm import tqdm  # deferred: tqdm only when a bar is shown

    bar = tqdm(items, desc=desc, total=total, file=stream, leave=False, dynamic_ncols=True,
               bar_format="{desc}: {n_fmt}/{total_fmt} [{elapsed}<{remaining}] {postfix}")
    try:
        for it in bar:
            bar.set_postfix_str(label(it))
            yield it
    finally:
        bar.close()


def progress_bar(total: int, desc: str = "", initial: int = 0, unit: str = "it", quiet: bool = False, stream=None):
    """A tqdm bar to ``update(n)`` by hand (e.g. as parallel results arrive), or ``None`` when quiet.

    Shown only on a terminal, like :func:`progress`.

    Parameters
    ----------
    total : number of steps.
    desc : label of the bar.
    initial : steps already done (e.g. cached results).
    unit : name of one step.
    quiet : never show anything.
    stream : where to draw (default ``sys.stderr``).

    Returns
    -------
    tqdm.tqdm or None

    Examples
    --------
    >>> progress_bar(10, desc="sweep") is None  # stderr is not a terminal here
    True
    """
    stream = sys.stderr if stream is None else stream
    if not progress_enabled(quiet, stream):
        return None
    from tqdm import tqdm  # deferred: tqdm only when a bar is shown

    return tqdm(total=total, initial=initial, file=stream, unit=unit, desc=desc, dynamic_ncols=True)
