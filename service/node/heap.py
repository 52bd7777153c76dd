"""Keep Python's cyclic garbage collector off the frame path.

After start-up the process holds a few hundred thousand long-lived objects
(torch, trimesh, pyrender, scipy, the models). Every full (generation 2)
collection walks all of them: in an 8 s, 1-object replay through the service
(gc callbacks around ``vipose-bench-service``'s ``run_once``) one full
collection ran on the rig's thread and took 126 ms, three frames' worth; with
the heap settled the same collection took 1 ms. :func:`settle` collects once and moves everything
alive into the permanent generation (:func:`gc.freeze`), so later full
collections only walk what was allocated since. Objects freed by reference
counting are still freed at once; only cyclic garbage among the frozen objects
stays (it was alive when frozen, so that is bounded by what start-up and
warm-ups built).
"""

from __future__ import annotations

import gc
import logging
import time

__all__ = ["settle"]

log = logging.getLogger(__name__)


def settle(why: str) -> None:
    """Collect, then freeze every surviving object out of the collector's way."""
    t0 = time.perf_counter()
    gc.collect()
    gc.freeze()
    log.debug("heap settled (%s): %d objects frozen, %.0f ms", why, gc.get_freeze_count(),
              1e3 * (time.perf_counter() - t0))
