"""A sweep on a real Ray cluster: a head and one worker node on 127.0.0.1 (no dashboard), started and
stopped by the test; the results equal the local run's, seed by seed."""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from rotorswarm.sweep import run_sweep, sweep_from_table

RAY = str(Path(sys.executable).with_name("ray"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ours(tmp: str, groups: set[int]) -> list[int]:
    """The processes of this test's cluster: in the process groups of its ``ray start``s or naming its folder."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().decode(errors="replace")
            pgid = os.getpgid(int(entry))
        except (OSError, ProcessLookupError):
            continue
        if pgid in groups or tmp in cmd:
            pids.append(int(entry))
    return pids


@pytest.fixture
def ray_cluster(monkeypatch):
    """``ray start`` a head and a worker node (1 CPU each) in a temporary folder; yields the address.

    The cluster uses Ray's token authentication (its default since Ray 2.61: ``ray start`` refuses to
    start a head without a token): a fresh token in the folder (mode 0600), named to both nodes and to
    this process, the sweep's driver, by ``RAY_AUTH_TOKEN_PATH`` — as docs/sweeps.md tells users to do.
    Everything they started is killed afterwards, by process group and by the folder in its command line.
    """
    tmp = tempfile.mkdtemp(prefix="rsray-", dir="/tmp")
    port = _free_port()
    token = Path(tmp) / "auth_token"
    token.touch(mode=0o600)
    token.write_text(secrets.token_hex(32))
    for name, value in (("RAY_AUTH_MODE", "token"), ("RAY_AUTH_TOKEN_PATH", str(token))):
        monkeypatch.setenv(name, value)
    env = dict(os.environ, RAY_TMPDIR=tmp, RAY_USAGE_STATS_ENABLED="0")
    groups: set[int] = set()
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--disable-usage-stats"]
    try:
        for args in (
            ["--head", "--port", str(port), "--include-dashboard=false", "--temp-dir", tmp],
            ["--address", f"127.0.0.1:{port}"],
        ):
            p = subprocess.Popen(
                [RAY, "start", *args, *common],
                env=env,
                start_new_session=True,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            groups.add(p.pid)
            out, _ = p.communicate(timeout=120)
            assert p.returncode == 0, out
        yield f"127.0.0.1:{port}"
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in _ours(tmp, groups):
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + 5
            while _ours(tmp, groups) and time.monotonic() < deadline:
                time.sleep(0.2)
        leftover = _ours(tmp, groups)
        shutil.rmtree(tmp, ignore_errors=True)
        assert not leftover, f"Ray processes left running: {leftover}"


def test_sweep_on_a_ray_cluster_equals_the_local_run(ray_cluster, tmp_path):
    spec = sweep_from_table(
        {
            "name": "ray",
            "controllers": ["geotrack", "robor+"],
            "scenarios": ["hover"],
            "seeds": 2,
            "duration_s": 1.5,
            "batch_size": 2,
            "parameters": {"mass_error": [-0.2, 0.2], "wind_m_s": [0.0, 1.0]},
        }
    )
    run = run_sweep(spec, tmp_path / "ray", ray=ray_cluster)
    assert run.status == "complete" and run.flown == 16 and run.failed == 0
    run_sweep(spec, tmp_path / "local", jobs=1)

    def rows(out):
        t = pq.read_table(out / "trials.parquet").to_pylist()
        return {r["trial_id"]: (r["seed"], r["rmse_m"], r["max_error_m"], r["max_tilt_deg"]) for r in t}

    ray_rows, local_rows = rows(tmp_path / "ray"), rows(tmp_path / "local")
    assert len(ray_rows) == 16 and ray_rows == local_rows
