"""``swarm up``'s exit status: the most serious outcome of a run, for scripts (``rotorswarm swarm --help``,
docs/swarm.md). The outcome of a run is judged by :func:`rotorswarm.swarm.launch.run_outcome`."""

from __future__ import annotations

EXIT_OK = 0
EXIT_PROCESS = 1
EXIT_USAGE = 2
EXIT_LOST = 3
EXIT_LANDED = 4
EXIT_NOT_REACHED = 5
EXIT_INTERRUPTED = 130

EXIT_CODES = {
    EXIT_OK: "flown as configured: every process ended well, no vehicle lost or landed, the formation reached",
    EXIT_PROCESS: "a process failed: it exited non-zero, or the world wrote no summary or an unfinished one, "
    "or agents were missing at the start",
    EXIT_USAGE: "bad input, refused before anything started",
    EXIT_LOST: "a vehicle flipped, crashed or left the flight area",
    EXIT_LANDED: "a vehicle was landed by the world's failsafe, or two came closer than min_separation − 5 cm",
    EXIT_NOT_REACHED: "everything flew and landed well, but the formation was not reached",
    EXIT_INTERRUPTED: "swarm up itself stopped by Ctrl-C before the end (a run stopped by swarm down is not "
    "judged and exits 0)",
}
"""Each exit status and what it means; when several apply, the smallest non-zero one."""
