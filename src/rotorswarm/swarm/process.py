"""What every swarm process shares: its log file, clean shutdown on SIGTERM, JSON status reports."""

from __future__ import annotations

import json
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any


def setup_logging(name: str, log_dir: str | Path | None) -> logging.Logger:
    """One log per process: ``<log_dir>/<name>.log`` (and stderr when there is no directory)."""
    log = logging.getLogger(f"rotorswarm.{name}")
    log.setLevel(logging.INFO)
    log.handlers.clear()
    log.propagate = False
    fmt = logging.Formatter("%(asctime)s.%(msecs)03d %(name)s %(levelname)s %(message)s", "%H:%M:%S")
    if log_dir is not None:
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        h: logging.Handler = logging.FileHandler(Path(log_dir) / f"{name}.log", mode="a")
    else:
        h = logging.StreamHandler(sys.stderr)
    h.setFormatter(fmt)
    log.addHandler(h)
    return log


def quiet_gc() -> None:
    """Move what start-up allocated (modules, compiled kernels, the stack) out of the collector's sight,
    so that collections during flight walk only the young objects of the control loop. The thresholds
    stay at their defaults: frequent small collections, not rare long ones that every process of a swarm
    would run at the same moment."""
    import gc

    gc.collect()
    gc.freeze()


def terminate_as_interrupt() -> None:
    """SIGTERM (``swarm down``, a test's teardown) stops the process like Ctrl-C: logs are flushed."""

    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def ignore_interrupts() -> None:
    """From here on (writing results, closing the session) a second SIGTERM or Ctrl-C is not obeyed."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class Status:
    """Publishes JSON status reports and events on ``rs/<swarm>/status/<who>``."""

    def __init__(self, session, key: str, who: str, log: logging.Logger) -> None:
        self.pub = session.declare_publisher(key)
        self.who = who
        self.log = log

    def report(self, **fields: Any) -> None:
        msg = {"who": self.who, "wall": time.time(), **fields}
        try:
            self.pub.put(json.dumps(msg, default=_plain).encode())
        except Exception as e:  # the network must never take the process down
            self.log.warning("status not sent: %s", e)

    def event(self, event: str, reason: str, **fields: Any) -> None:
        self.log.warning("%s: %s", event, reason)
        self.report(event=event, reason=reason, **fields)


def _plain(o: Any) -> Any:
    try:
        return o.tolist()
    except AttributeError:
        return str(o)
