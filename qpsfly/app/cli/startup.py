"""A command's start-up without the cyclic garbage collector.

A command imports numpy, scipy, numba, pyproj and pymavlink and builds its objects: some
10^5 objects that live as long as the process. With CPython's default thresholds the
collector runs about 300 times while they are created and walks all of them twice (about
0.11 s of a SITL's start-up, timed with ``gc.callbacks``). :func:`start_up` turns it off
for that phase, then freezes what exists (``gc.freeze``: no collection walks those objects
again, nor the log writer's after it forks, which keeps their pages shared) and turns it
back on. The few thousand objects that start-up left in reference cycles stay with them.

Freezing is for a process that runs one command: the command line's ``main()`` claims the
process (:func:`claim_process`) only when it runs the process's own arguments. A caller
that runs ``main([...])`` in its own process (the tests do) keeps its collector as it is.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["claim_process", "start_up"]

_process_claimed = False


def claim_process() -> None:
    """This process runs one command: :func:`start_up` applies from now on."""
    global _process_claimed
    _process_claimed = True


@contextmanager
def start_up(*, own_process: bool | None = None) -> Iterator[None]:
    """Run the block (imports and set-up) with the collector off; freeze, then turn it on.

    Parameters
    ----------
    own_process : bool, optional
        Whether this process runs one command; default: whether :func:`claim_process` ran.
        False: the block runs with the collector as it is.

    A collector that was off already stays off.
    """
    if not (_process_claimed if own_process is None else own_process):
        yield
        return
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was_enabled:
            gc.enable()
