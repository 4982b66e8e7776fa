"""The lockstep Betaflight SITL of the firmware-in-the-loop rig (``bridges/sitl_lockstep.py``).

The real rig build (``make sitl``: Betaflight 4.6.0's SITL with ``sitl_patches/lockstep.patch``), each SITL
in a network namespace of its own made by the test process (root, as CI runs; skipped otherwise):

* the same packets (a still vehicle, then armed and a scripted RC sequence over the UDP radio) give
  bit-identical servo outputs on two runs, on a run paused for 1 s of wall time, and on two SITLs stepped
  together;
* the clock follows the packets: 2 s of simulated time take well under 2 s of wall time, a 1 s pause changes
  nothing, and the radio failsafe fires ``failsafe_delay`` of simulated time after the radio falls silent,
  however fast or slowly the packets come;
* arming waits for the calibrations on simulated time, and MSP (through a forwarded port) and the MSP
  override work while stepped;
* a world killed with SIGKILL leaves no SITL, namespace or port behind.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rotorswarm.bridges import firmware
from rotorswarm.bridges import sitl_lockstep as ls
from rotorswarm.bridges.betaflight import fdm_bytes, private_netns_command
from rotorswarm.bridges.firmware import SitlError, apply_patch, find_sitl
from rotorswarm.bridges.msp import MspClient
from rotorswarm.errors import ConfigError

pytestmark = [pytest.mark.serial]

try:
    RIG: Path | None = find_sitl(variant="rig")
    WHY = ""
except SitlError as e:
    RIG, WHY = None, str(e)

needs_rig = pytest.mark.skipif(RIG is None, reason=f"the rig SITL is not built ({WHY})")

DT = 1.0 / ls.LOOP_HZ
ARM_AT = 2500  # step at which the radio's arm switch goes high
STEPS = 5000


@pytest.fixture(scope="module")
def netns_ok() -> None:
    try:
        ls.NetNamespace().close()
    except SitlError as e:
        pytest.skip(str(e))


@pytest.fixture
def sitl(netns_ok):
    with ls.NetNamespace() as ns, ls.LockstepSitl(netns=ns) as s:
        yield s


def _fdm_script(n: int) -> list[bytes]:
    """State packets of a vehicle held level at the origin, its gyro still (for the calibration) until the
    arm switch goes high, then reading a slow wobble (rad/s)."""
    out = []
    for k in range(n):
        w = 0.2 * np.array([math.sin(2 * math.pi * k / 400), math.cos(2 * math.pi * k / 650), math.sin(k / 90)])
        w = w if k >= ARM_AT else np.zeros(3)
        out.append(fdm_bytes(k * DT, w, np.array([0.0, 0.0, 9.80665]), np.eye(3), np.zeros(3), np.zeros(3)))
    return out


FDMS = _fdm_script(8000)


def _rc_script(k: int) -> list[int]:
    """The radio: arm switch low until ARM_AT, then high (throttle low: Betaflight arms), then scripted sticks."""
    if k < ARM_AT:
        return ls.sticks()
    if k < ARM_AT + 300:
        return ls.sticks(arm=True)
    s = (k - ARM_AT - 300) / 1000.0
    return ls.sticks(
        roll=round(1500 + 150 * math.sin(2 * math.pi * 0.7 * s)),
        pitch=round(1500 + 120 * math.sin(2 * math.pi * 1.1 * s + 1.0)),
        throttle=round(1350 + 150 * math.sin(2 * math.pi * 0.5 * s)),
        yaw=round(1500 + 80 * math.sin(2 * math.pi * 0.3 * s)),
        arm=True,
    )


def _fly(step, send_rc, n: int = STEPS, pause_at: int | None = None, rc_until: int | None = None) -> np.ndarray:
    """Step the scripted sequence; every servo output, (n, 4) (or (n, N, 4) through a rig)."""
    out = []
    for k in range(n):
        if k % 10 == 0 and (rc_until is None or k < rc_until):
            send_rc(k * DT, _rc_script(k))
        if k == pause_at:
            time.sleep(1.0)  # the world stops for 1 s of wall time
        out.append(step(k * DT, FDMS[k]))
    return np.array(out)


def _fly_sitl(s: ls.LockstepSitl, **kw) -> np.ndarray:
    return _fly(s.step, s.send_rc, **kw)


@pytest.fixture(scope="module")
def reference(netns_ok) -> dict:
    """One run of the script: its outputs and the wall time of 2000 steps (2 s of simulated time)."""
    if RIG is None:
        pytest.skip(f"the rig SITL is not built ({WHY})")
    with ls.NetNamespace() as ns, ls.LockstepSitl(netns=ns) as s:
        walls = []

        def timed(t: float, fdm: bytes) -> np.ndarray:
            walls.append(time.perf_counter())
            return s.step(t, fdm)

        out = _fly(timed, s.send_rc)
    return {"out": out, "wall_2000_s": walls[4999] - walls[2999]}


@needs_rig
def test_the_same_packets_give_bit_identical_servo_outputs(reference, sitl):
    ref = reference["out"]
    assert ref.shape == (STEPS, 4)
    assert np.all(ref[:ARM_AT] == 0.0)  # disarmed: motors stopped
    armed = ref[ARM_AT + 300 :]  # armed within 0.3 s (at idle) of the switch
    assert np.all(armed > 0.03), "the SITL did not arm (or disarmed) in lockstep"
    assert np.std(armed) > 0.01  # the sticks and the gyro move the outputs: a non-trivial sequence
    again = _fly_sitl(sitl)
    assert again.tobytes() == ref.tobytes()


@needs_rig
def test_the_sitl_clock_follows_the_packets_not_the_wall(reference, sitl):
    # 2 s of simulated time, sent as fast as possible, took well under 2 s of wall time ...
    assert reference["wall_2000_s"] < 1.0, reference["wall_2000_s"]
    # ... and a world that stops for 1 s of wall time in mid-flight changes nothing: no RC loss, no failsafe,
    # no free-running PID loop (bit-identical outputs).
    paused = _fly_sitl(sitl, pause_at=3500)
    assert paused.tobytes() == reference["out"].tobytes()


@needs_rig
def test_the_radio_failsafe_fires_after_failsafe_delay_of_simulated_time(sitl):
    """Radio silent from step 6000 (after Betaflight's 5 s power-on delay, when it starts monitoring the link),
    state packets as fast as possible, with a 1 s wall pause in the silence: DROP disarms 1.5 s
    (``failsafe_delay``) of simulated time after the last RC packet."""
    last_rc = 5990
    out = _fly_sitl(sitl, n=8000, pause_at=6700, rc_until=6000)
    assert np.all(out[ARM_AT + 300 : 6000] > 0.03)
    off = np.nonzero(np.all(out[6000:] == 0.0, axis=1))[0]
    assert off.size, "no failsafe"
    disarmed_after_s = (6000 + off[0] - last_rc) * DT
    assert 1.5 <= disarmed_after_s <= 1.6, disarmed_after_s
    assert np.all(out[6000 + off[0] :] == 0.0)  # DROP: disarmed for good
    with sitl.msp() as msp:
        k = iter(range(8000, 8000 + 2000))
        st = ls.while_stepping(msp.status, lambda: sitl.step(next(k) * DT, FDMS[0]))
    assert not st.armed and {"FAILSAFE", "RXLOSS"} <= set(st.arming_disabled), st


@needs_rig
def test_arming_waits_for_the_calibrations_on_simulated_time(sitl):
    """MSP (polled while stepping) shows CALIB until the gyro and barometer calibrations are done, 1–3 s of
    simulated time in (a small part of that in wall time), the PID loop at 1 kHz; the radio then arms it."""
    k = 0
    channels = ls.sticks()

    def step() -> np.ndarray:
        nonlocal k
        if k % 10 == 0:
            sitl.send_rc(k * DT, channels)
        m = sitl.step(k * DT, FDMS[0])
        k += 1
        return m

    wall0 = time.perf_counter()
    with sitl.msp() as msp:
        first = ls.while_stepping(msp.status, step)
        assert "CALIB" in first.arming_disabled, first  # gyro and barometer calibration run on packets
        assert first.cycle_time_us == 1000  # the PID loop at 1 kHz of simulated time
        calibrated_at = None
        while k < 10000:
            st = ls.while_stepping(msp.status, step)
            if "CALIB" not in st.arming_disabled:
                calibrated_at = k * DT
                break
            for _ in range(50):
                step()
        assert calibrated_at is not None and 1.0 <= calibrated_at <= 3.0, calibrated_at
        assert set(st.arming_disabled) <= {"RXLOSS"}, st
        while k < 10000 and ls.while_stepping(msp.status, step).arming_disabled:
            for _ in range(50):
                step()
        channels = ls.sticks(arm=True)
        for _ in range(100):
            step()
        st = ls.while_stepping(msp.status, step)
    assert st.armed, st
    assert np.all(step() > 0)  # armed: idle spin
    assert time.perf_counter() - wall0 < 10.0  # seconds of simulated time, a fraction of it in wall time
    # The servo packet answering a state packet is the PID's response to that packet's gyro (no packet late):
    # a roll rate in this packet moves the RIGHT and LEFT motors (QUADP 2 and 3) apart in its own reply.
    channels = ls.sticks(arm=True, throttle=1300)
    for _ in range(300):
        before = step()
    assert np.all(before == before[0]) and before[0] > 0.2, before
    spin = fdm_bytes(0.0, np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 9.80665]), np.eye(3), np.zeros(3), np.zeros(3))
    spun = sitl.step(k * DT, spin)
    assert spun[1] > before[1] + 0.1 and spun[2] < before[2] - 0.1, (before, spun)


@needs_rig
def test_msp_override_takes_the_masked_channels_and_the_radio_keeps_its_switch(sitl):
    """AUX2 high on the radio (the override switch): roll, pitch, throttle, yaw and AUX1 (ARM) come from
    MSP_SET_RAW_RC; AUX2 low hands them back to the radio, whose arm switch is low (it disarms)."""
    k = 0
    radio = ls.sticks(override=True)
    motors = np.zeros(4)

    def step() -> None:
        nonlocal k, motors
        if k % 10 == 0:
            sitl.send_rc(k * DT, radio)
        motors = sitl.step(k * DT, FDMS[0])
        k += 1

    def steps(n: int) -> None:
        for _ in range(n):
            step()

    with sitl.msp() as msp:

        def raw(throttle: int, arm: bool) -> None:
            ch = [1500, 1500, throttle, 1500, 2000 if arm else 1000] + [1000] * 11
            ls.while_stepping(lambda: msp.request(ls.MSP_SET_RAW_RC, struct.pack("<16H", *ch)), step)

        raw(1000, arm=False)
        steps(2500)  # calibrations, radio link up
        assert not ls.while_stepping(msp.status, step).armed
        raw(1000, arm=True)  # the agent arms
        steps(200)
        assert ls.while_stepping(msp.status, step).armed
        raw(1600, arm=True)
        steps(200)
        np.testing.assert_allclose(motors, 0.6, atol=0.01)  # MSP's throttle, not the radio's 1000
        radio = ls.sticks(override=False)  # the pilot takes over: radio throttle low, arm switch low
        steps(200)
        assert not ls.while_stepping(msp.status, step).armed
    assert np.all(motors == 0.0)


@needs_rig
def test_two_sitls_in_two_namespaces_are_driven_from_one_process(reference, netns_ok):
    with ls.LockstepRig(2) as rig:
        a, b = rig.sitls
        assert a.netns.inode != b.netns.inode
        for s in rig.sitls:  # each SITL runs in its own namespace, not in ours
            assert os.stat(f"/proc/{s.proc.pid}/ns/net").st_ino == s.netns.inode
        assert os.stat("/proc/self/ns/net").st_ino not in (a.netns.inode, b.netns.inode)
        out = _fly(lambda t, fdm: rig.step(t, [fdm, fdm]), lambda t, ch: rig.send_rc(t, [ch, ch]))
        assert out.shape == (STEPS, 2, 4)
        for i in range(2):  # stepped together, each gives the reference run's outputs bit for bit
            assert out[:, i].tobytes() == reference["out"].tobytes()
        # the agents' way in: MSP through a port of this namespace forwarded into each SITL's
        ports = {port for _, port in rig.msp_addresses}
        assert len(ports) == 2
        k = iter(range(STEPS, STEPS + 5000))
        for host, port in rig.msp_addresses:
            with MspClient(host, port) as msp:
                st = ls.while_stepping(msp.status, lambda: rig.step(next(k) * DT, [FDMS[0]] * 2))
            assert st.armed and st.cycle_time_us == 1000, st


_WORLD = """
import json, sys, time
from rotorswarm.bridges import sitl_lockstep as ls
rig = ls.LockstepRig(2)
rig.start()
for k in range(50):
    rig.step(k / 1000, [ls.still_fdm()] * 2)
print(json.dumps({"pids": [s.proc.pid for s in rig.sitls], "inodes": [ns.inode for ns in rig.namespaces],
                  "workdirs": [str(s.workdir) for s in rig.sitls], "msp": rig.msp_addresses}), flush=True)
time.sleep(60)
"""


def _net_inodes(started_before: float = math.inf) -> dict[int, list[str]]:
    """The network namespaces of the processes started before ``started_before`` (s since boot):
    inode → ``pid command`` of each. (A freed namespace's inode number is soon reused by a new one.)"""
    found: dict[int, list[str]] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ino = os.stat(p / "ns" / "net").st_ino
                started = int((p / "stat").read_text().rsplit(")", 1)[1].split()[19]) / os.sysconf("SC_CLK_TCK")
                cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:80]
            except (OSError, IndexError, ValueError):
                continue
            if started < started_before:
                found.setdefault(ino, []).append(f"{p.name} {cmd}")
    return found


def _uptime_s() -> float:
    return float(Path("/proc/uptime").read_text().split()[0])


@needs_rig
def test_a_killed_world_leaves_no_sitl_namespace_or_port_behind(netns_ok):
    netns_before = sorted(os.listdir("/run/netns")) if os.path.isdir("/run/netns") else []
    world = subprocess.Popen([sys.executable, "-c", _WORLD], stdout=subprocess.PIPE, text=True)
    try:
        line = world.stdout.readline()
        assert line, "the world did not start its rig"
        info = json.loads(line)
        assert set(info["inodes"]) <= set(_net_inodes())  # alive: the SITLs are in their namespaces
    finally:
        killed_at = _uptime_s()
        world.send_signal(signal.SIGKILL)
        world.wait()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(Path(f"/proc/{p}").exists() for p in info["pids"]):
        time.sleep(0.05)
    for pid in info["pids"]:  # PR_SET_PDEATHSIG: the SITLs went with their world (zombies count as gone)
        status = Path(f"/proc/{pid}/status")
        assert not status.exists() or "zombie" in status.read_text(), pid
    left = {ino: who for ino, who in _net_inodes(started_before=killed_at).items() if ino in info["inodes"]}
    assert not left  # no process of ours left in either namespace: the kernel freed them
    for host, port in info["msp"]:
        with pytest.raises(OSError), socket.create_connection((host, port), timeout=1.0):
            pass
    assert (sorted(os.listdir("/run/netns")) if os.path.isdir("/run/netns") else []) == netns_before
    # the dead world's working directories go with the next lockstep SITL (or this sweep)
    assert all(Path(d).exists() for d in info["workdirs"])
    removed = ls.sweep_stale_workdirs()
    assert {str(d) for d in removed} >= set(info["workdirs"])


@needs_rig
def test_a_dead_sitl_is_one_clear_error_not_a_hang(netns_ok):
    with ls.NetNamespace() as ns, ls.LockstepSitl(ls.LockstepConfig(reply_timeout_s=0.5), netns=ns) as s:
        s.step(0.0, FDMS[0])
        s.proc.kill()
        s.proc.wait()
        t0 = time.monotonic()
        with pytest.raises(SitlError, match="exited with status") as e:
            s.step(DT, FDMS[1])
        assert time.monotonic() - t0 < 2.0 and "\n" not in str(e.value)


def test_the_configuration_is_checked_by_name():
    with pytest.raises(ConfigError, match=r"lockstep\.override_aux"):
        ls.LockstepConfig(override_aux=1)  # AUX1 is ARM
    with pytest.raises(ConfigError, match=r"lockstep\.override_channels"):
        ls.LockstepConfig(override_channels=(0, 1, 5))  # channel 5 is AUX2, the override switch
    with pytest.raises(ConfigError, match=r"lockstep\.failsafe_procedure"):
        ls.LockstepConfig(failsafe_procedure="HOVER")
    cli = ls.LockstepConfig().cli()
    assert "aux 1 50 1 1700 2100 0 0" in cli  # MSP OVERRIDE (box 50) on AUX2 high
    assert "set msp_override_channels_mask = 31" in cli  # roll, pitch, throttle, yaw, AUX1
    assert "set msp_override_failsafe = OFF" in cli and "set failsafe_delay = 15" in cli


def test_the_rig_binary_is_found_by_variant_and_refused_when_stale(tmp_path):
    with pytest.raises(SitlError, match=r"rig build\) not built.*make sitl"):
        find_sitl(tmp_path, variant="rig")
    with pytest.raises(SitlError, match="unknown Betaflight SITL variant"):
        find_sitl(tmp_path, variant="turbo")
    b = tmp_path / "bin" / firmware.binary_name("rig")
    b.parent.mkdir()
    b.write_bytes(b"")
    b.chmod(0o755)
    with pytest.raises(SitlError, match="out of date"):
        find_sitl(tmp_path, variant="rig")
    (tmp_path / "bin" / (b.name + ".patches.sha256")).write_text(firmware.rig_patches_digest() + "\n")
    assert find_sitl(tmp_path, variant="rig") == b


def test_patches_apply_exactly_or_say_which_hunk_does_not(tmp_path):
    (tmp_path / "src").mkdir()
    f = tmp_path / "src" / "a.c"
    f.write_text("int a;\nint b;\nint c;\nint d;\n")
    patch = "a comment\n--- a/src/a.c\n+++ b/src/a.c\n@@ -2,2 +2,3 @@\n int b;\n+int b2;\n int c;\n"
    assert apply_patch(patch, tmp_path) == ["src/a.c"]
    assert f.read_text() == "int a;\nint b;\nint b2;\nint c;\nint d;\n"
    with pytest.raises(ValueError, match=r"src/a\.c: the hunk at line 2 does not match"):
        apply_patch(patch.replace(" int c;", " int x;"), tmp_path)


def test_the_rig_patch_applies_to_the_unpacked_stock_source(tmp_path):
    stock = next((firmware.cache_dir() / "src").glob("betaflight-*/betaflight/firmware"), None)
    if stock is None:
        pytest.skip("the stock SITL source is not unpacked (make sitl)")
    text = (firmware.PATCHES_DIR / "lockstep.patch").read_text()
    files = [ln[6:].strip() for ln in text.splitlines() if ln.startswith("+++ b/")]
    for rel in files:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes((stock / rel).read_bytes())
    assert sorted(apply_patch(text, tmp_path)) == sorted(files)
    assert "#define SIMULATOR_GYROPID_SYNC" in (tmp_path / "src/platform/SIMULATOR/target/SITL/target.h").read_text()


_CURRENT_NS = """
from rotorswarm.bridges import sitl_lockstep as ls
with ls.LockstepSitl() as s:
    out = [s.step(k / 1000, ls.still_fdm()) for k in range(100)]
print("ok", len(out), s.steps)
"""


@needs_rig
def test_without_a_namespace_of_its_own_it_runs_in_the_current_private_one(monkeypatch):
    r = subprocess.run(
        private_netns_command([sys.executable, "-c", _CURRENT_NS]), capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and "ok 100 100" in r.stdout, r.stderr[-2000:]
    monkeypatch.setattr(ls, "in_private_netns", lambda: False)
    with pytest.raises(SitlError, match="private network namespace"):
        ls.LockstepSitl()
