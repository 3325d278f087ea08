"""A command's start-up without the cyclic garbage collector.

A command imports numpy, scipy, numba, pyproj and pymavlink and builds its objects: some
10^5 objects that live as long as the process. With CPython's default thresholds the
collector runs about 300 times while they are created and walks all of them twice (about
0.11 s of a SITL's start-up, timed with ``gc.callbacks``). :func:`start_up` turns it off
for that phase, then freezes what exists (``gc.freeze``: no collection walks those objects
again, nor the log writer's after it forks, which keeps their pages shared) and turns it
back on. The few thousand objects that start-up left in reference cycles stay with them.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["start_up"]


@contextmanager
def start_up() -> Iterator[None]:
    """Run the block (imports and set-up) with the collector off; freeze, then turn it on.

    A collector that was off already stays off.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was_enabled:
            gc.enable()
