"""Logging set-up (text or one JSON object per line) and rate-limited warnings.

Messages say what happened and what to do; a flood of identical problems (a
publisher sending bad frames at 30 Hz) is logged once per interval per key with
the number suppressed since, so the log stays readable and cheap.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time

__all__ = ["JsonFormatter", "RateLimitedLog", "setup_logging"]

_TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class JsonFormatter(logging.Formatter):
    """One JSON object per record: ts (wall, s), level, logger, msg, and exc if any."""

    def format(self, record: logging.LogRecord) -> str:
        doc = {"ts": round(record.created, 6), "level": record.levelname,
               "logger": record.name, "msg": record.getMessage(),
               "thread": record.threadName}
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc)


def setup_logging(level: str = "INFO", fmt: str = "text") -> None:
    """Configure the root logger on stderr (idempotent: replaces its handlers)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(_TEXT_FORMAT))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)


class RateLimitedLog:
    """Log a message at most once per ``interval_s`` per key. Thread-safe.

    At most ``max_keys`` keys are remembered (keys made of peer-chosen ids must not
    grow without bound): when full, keys not logged within the interval are
    forgotten, and if none is, new keys share one overflow key.
    """

    OVERFLOW = "(too many keys)"

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0,
                 max_keys: int = 1024) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self.max_keys = max_keys
        self._last: dict[str, tuple[float, int]] = {}
        self._lock = threading.Lock()

    def _key(self, key: str, now: float) -> str:
        """``key``, or the overflow key when the table is full (call under the lock)."""
        if key in self._last or len(self._last) < self.max_keys:
            return key
        for k in [k for k, (t, _) in self._last.items() if now - t >= self.interval_s]:
            del self._last[k]
        return key if len(self._last) < self.max_keys else self.OVERFLOW

    def keys(self) -> int:
        """Keys remembered now."""
        with self._lock:
            return len(self._last)

    def log(self, level: int, key: str, msg: str, *args: object,
            exc_info: bool = False) -> None:
        """Log ``msg % args`` unless ``key`` was logged less than interval_s ago
        (``exc_info``: with the current exception's traceback)."""
        now = time.monotonic()
        with self._lock:
            key = self._key(key, now)
            last, suppressed = self._last.get(key, (-1e18, 0))
            if now - last < self.interval_s:
                self._last[key] = (last, suppressed + 1)
                return
            self._last[key] = (now, 0)
        if suppressed:
            msg += f" [{suppressed} more like this in the last {self.interval_s:g} s]"
        self.logger.log(level, msg, *args, exc_info=exc_info)

    def warning(self, key: str, msg: str, *args: object) -> None:
        """:meth:`log` at WARNING."""
        self.log(logging.WARNING, key, msg, *args)

    def error(self, key: str, msg: str, *args: object) -> None:
        """:meth:`log` at ERROR."""
        self.log(logging.ERROR, key, msg, *args)
