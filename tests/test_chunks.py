"""A running log written as it goes (sim/chunks.py): a process killed with SIGKILL loses at most a second."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from rotorswarm.sim.chunks import ChunkedLog, read_log
from rotorswarm.sim.scenario import build_simulation, load_scenario

# The child flies the circle scenario paced by the wall clock, writes its log every 0.5 s and prints
# its simulation time every 20 ms (flushed): the last printed time before the kill is the truth.
CHILD = """
import sys
from rotorswarm.sim.chunks import ChunkedLog
from rotorswarm.sim.clock import WallClock
from rotorswarm.sim.scenario import build_simulation, load_scenario
sim = build_simulation(load_scenario("circle"))
sim.clock = WallClock()
chunks = ChunkedLog(sim, sys.argv[1], "run", 0.5)
def progress(t):
    chunks.poll()
    print(f"{t:.4f}", flush=True)
sim.run(60.0, progress=progress)
"""


def test_a_killed_run_keeps_its_log_to_within_a_second_of_the_kill(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    seen = []
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end:
            line = proc.stdout.readline()
            if not line:
                break
            seen.append(float(line))
            if seen[-1] > 4.0:  # well into the flight: several parts written
                break
        os.kill(proc.pid, signal.SIGKILL)
        # Whatever the child printed before it died (the pipe holds it) is simulation time it reached.
        rest = proc.stdout.read()
        seen += [float(x) for x in rest.split()]
    finally:
        proc.kill()
        proc.wait()
    assert seen and seen[-1] > 4.0
    table = read_log(tmp_path, "run")
    t = table["t"].to_numpy()
    assert np.all(np.diff(t) > 0)  # the parts in order, no row twice
    assert t[0] == 0.0
    # At most the write period (0.5 s) plus one progress interval lost; 1 s is the promise.
    assert seen[-1] - t[-1] < 1.0, (seen[-1], t[-1])
    assert not (tmp_path / "run.parquet").exists()
    assert all(np.isfinite(table[c].to_numpy()).all() for c in ("position_x", "position_y", "position_z"))


def test_a_completed_log_is_one_file_equal_to_the_run(tmp_path):
    sim = build_simulation(load_scenario("hover"))
    chunks = ChunkedLog(sim, tmp_path, "run", every_s=1e-6)  # a part at every poll
    res = sim.run(1.0, progress=lambda t: chunks.poll())
    chunks.flush()
    parts = read_log(tmp_path, "run")
    assert parts.num_rows == len(res.t)
    np.testing.assert_array_equal(parts["position_z"].to_numpy(), res.log["position"][:, 0, 2])
    path = chunks.complete(res)
    assert path.exists() and not (tmp_path / "run.parts").exists()
    whole = pq.read_table(path)
    assert whole.column_names == parts.column_names
    np.testing.assert_array_equal(whole["t"].to_numpy(), res.t)


def test_no_log_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no run\.parquet"):
        read_log(tmp_path, "run")
    with pytest.raises(ValueError, match="every_s"):
        ChunkedLog(build_simulation(load_scenario("hover")), tmp_path, "run", every_s=0.0)
