"""Keep Python's cyclic garbage collector off the frame path.

A full collection walks every long-lived object start-up left (torch, trimesh,
pyrender, scipy, the models) and stalls a rig's thread for frames (docs/service.md,
"Why the network is traced and the heap frozen"). :func:`settle` collects once
and freezes the survivors (:func:`gc.freeze`), so later collections walk only
what was allocated since; cyclic garbage among the frozen objects stays.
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
