"""The NatNet server against two real clients (libmotioncapture's optitrack backend and ``natnet``), and
:func:`rotorswarm.sensing.mocap_source.open_mocap` (the worker process, the mock backend, the errors).

Everything binds to 127.0.0.1 (libmotioncapture and ``natnet`` bind their own receive sockets where their
code says: ``0.0.0.0:data_port`` and ``group:data_port``); multicast frames are sent on the loopback
interface only (``IP_MULTICAST_IF=127.0.0.1``). Ports are picked free for each test.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.geometry import euler_to_rotation, rot_z
from rotorswarm.sensing.mocap_source import (
    MocapConnectError,
    MocapError,
    MocapTimeout,
    mock_options,
    open_mocap,
)
from rotorswarm.sensing.natnet import (
    MAX_REQUEST_BYTES,
    NAT_CONNECT,
    NAT_KEEPALIVE,
    NAT_REQUEST_MODELDEF,
    NatNetServer,
    from_y_up,
    parse_model_definitions,
    parse_server_info,
    quaternion_xyzw,
    query_natnet,
    rotation_from_xyzw,
)

natnet = pytest.importorskip("natnet")
pytest.importorskip("motioncapture")

pytestmark = [pytest.mark.serial]

BODIES = {"cf1": 1, "cf2": 7, "tello": 12}
VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1)]
RATE_HZ = 100.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def group_for(port: int) -> str:
    """A multicast group of the administratively scoped range, different per test."""
    return f"239.255.{(port >> 8) & 0xFF}.{port & 0xFF}"


def loopback_multicast_works() -> bool:
    group, port = "239.255.42.98", free_udp_port()
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx,
    ):
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        rx.bind((group, port))
        rx.setsockopt(
            socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + socket.inet_aton("127.0.0.1")
        )
        rx.settimeout(1.0)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        tx.sendto(b"probe", (group, port))
        try:
            return rx.recv(16) == b"probe"
        except TimeoutError:
            return False


@pytest.fixture(scope="module")
def multicast() -> None:
    if not loopback_multicast_works():
        pytest.skip("multicast on the loopback interface does not work here")


def pose_at(name: str, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The published pose of ``name`` in frame ``k``: x grows by 1 mm a frame (frames are told apart by it)."""
    i = list(BODIES).index(name)
    p = np.array([0.25 + 0.001 * k, -1.5 + 0.75 * i, 0.5 + 0.1 * i])
    R = np.asarray(euler_to_rotation(0.1 * (i + 1), -0.2 + 0.05 * i, 0.01 * k + i)) @ np.eye(3)
    return p, R


class Streamer:
    """Publishes all of BODIES (but those in ``lost``) at RATE_HZ from a thread; remembers what it sent."""

    def __init__(self, server: NatNetServer) -> None:
        self.server = server
        self.lost: set[str] = set()
        self.sent: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        self.by_x: dict[float, int] = {}  # float32 x of cf1 → frame number
        self.publish_ns: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        k = 0
        start = time.monotonic()
        while not self._stop.is_set():
            k += 1
            poses = {name: pose_at(name, k) for name in BODIES if name not in self.lost}
            self.sent[k] = poses
            self.by_x[float(np.float32(pose_at("cf1", k)[0][0]))] = k
            self.publish_ns[k] = time.monotonic_ns()
            self.server.publish(k, k / RATE_HZ, poses)
            self._stop.wait(max(start + k / RATE_HZ - time.monotonic(), 0.0))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


@pytest.fixture
def serve() -> Callable[..., tuple[NatNetServer, Streamer]]:
    made: list[tuple[NatNetServer, Streamer]] = []

    def make(**kw) -> tuple[NatNetServer, Streamer]:
        data_port = kw.pop("data_port", None) or free_udp_port()
        kw.setdefault("multicast_group", group_for(data_port))
        server = NatNetServer(kw.pop("bodies", BODIES), command_port=0, data_port=data_port, **kw)
        streamer = Streamer(server)
        made.append((server, streamer))
        return server, streamer

    yield make
    for server, streamer in made:
        streamer.stop()
        server.close()


class NatNetReader:
    """The ``natnet`` package's client, collecting frames and descriptions."""

    def __init__(self, server: NatNetServer, multicast: bool = True) -> None:
        self.frames: list = []
        self.descriptions: list = []
        self.client = natnet.NatNetClient(
            server_ip_address="127.0.0.1",
            local_ip_address="127.0.0.1",
            multicast_address=server.multicast_group or "239.255.42.99",
            command_port=server.command_port,
            data_port=server.data_port,
            use_multicast=multicast,
        )
        self.client.on_data_frame_received_event.handlers.append(self.frames.append)
        self.client.on_data_description_received_event.handlers.append(self.descriptions.append)
        self.client.connect(timeout=2.0)
        self.client.run_async()
        self.client.request_modeldef()

    def wait(self, n_frames: int, timeout_s: float = 3.0) -> None:
        deadline = time.monotonic() + timeout_s
        while (len(self.frames) < n_frames or not self.descriptions) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert self.descriptions, "no model definitions"
        assert len(self.frames) >= n_frames, f"only {len(self.frames)} frames"

    def names(self) -> dict[int, str]:
        return {d.id_num: d.name for d in self.descriptions[-1].rigid_bodies}

    def close(self) -> None:
        self.client.shutdown()


@pytest.fixture
def natnet_reader() -> Callable[..., NatNetReader]:
    made: list[NatNetReader] = []

    def make(server: NatNetServer, multicast: bool = True) -> NatNetReader:
        reader = NatNetReader(server, multicast)
        made.append(reader)
        return reader

    yield make
    for reader in made:
        reader.close()


def assert_natnet_frames_match(reader: NatNetReader, streamer: Streamer, up_axis: str = "z") -> int:
    names = reader.names()
    assert sorted(names.values()) == sorted(BODIES)
    assert {names[i]: i for i in names} == BODIES
    checked = 0
    for frame in list(reader.frames)[-20:]:
        k = frame.prefix.frame_number
        sent = streamer.sent[k]
        assert frame.suffix.timestamp == pytest.approx(k / RATE_HZ, abs=1e-12)
        for rb in frame.rigid_bodies:
            name = names[rb.id_num]
            assert rb.tracking_valid is (name in sent)
            if name not in sent:
                continue
            p, R = sent[name]
            got_p, got_R = np.array(rb.pos, float), rotation_from_xyzw(*rb.rot)
            if up_axis == "y":
                np.testing.assert_array_equal(got_p, np.float32([p[0], p[2], -p[1]]))
                got_p, got_R = from_y_up(got_p, got_R)
            else:
                np.testing.assert_array_equal(got_p, p.astype(np.float32))  # exactly float32(p)
                np.testing.assert_array_equal(rb.rot, np.float32(quaternion_xyzw(R.tolist())))
            np.testing.assert_allclose(got_p, p, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(got_R, R, atol=1e-6)
            checked += 1
    return checked


# ---------------------------------------------------------------------- (a) the natnet package's client


@pytest.mark.parametrize("version", VERSIONS, ids=lambda v: f"natnet{v[0]}.{v[1]}")
def test_natnet_client_reads_published_poses(multicast, serve, natnet_reader, version):
    server, streamer = serve(natnet_version=version)
    reader = natnet_reader(server)
    reader.wait(20)
    info = reader.client.server_info
    assert info.application_name == "Motive"
    assert info.nat_net_protocol_version.components[:2] == version
    assert assert_natnet_frames_match(reader, streamer) >= 20 * len(BODIES)
    numbers = [f.prefix.frame_number for f in reader.frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)


def test_natnet_client_unicast(serve, natnet_reader):
    server, streamer = serve(multicast_group=None)
    reader = natnet_reader(server, multicast=False)
    reader.wait(20)
    assert assert_natnet_frames_match(reader, streamer) > 0
    assert len(server.clients()) == 1  # registered by its keep-alives


def test_axes_round_trip_and_y_up(multicast, serve, natnet_reader):
    """A yaw of +90° about z turns the body's x axis onto the world's +y; Y-up streams C p, C R Cᵀ."""
    R = np.asarray(rot_z(math.pi / 2))
    qx, qy, qz, qw = quaternion_xyzw(R.tolist())
    assert (qx, qy) == (0.0, 0.0) and qz == pytest.approx(math.sqrt(0.5)) and qw == pytest.approx(math.sqrt(0.5))
    np.testing.assert_allclose(rotation_from_xyzw(qx, qy, qz, qw) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    server, streamer = serve(up_axis="y")
    reader = natnet_reader(server)
    reader.wait(10)
    assert assert_natnet_frames_match(reader, streamer, up_axis="y") > 0


# ---------------------------------------------------------------------- (b) libmotioncapture's optitrack backend


def assert_mocap_frame_matches(frame: dict, streamer: Streamer, expect: set[str]) -> int:
    assert set(frame) == expect
    k = streamer.by_x[float(np.float32(frame["cf1"][0][0]))]
    for name, (p, R) in frame.items():
        sent_p, sent_R = streamer.sent[k][name]
        np.testing.assert_array_equal(p, sent_p.astype(np.float32))
        np.testing.assert_allclose(R, sent_R, atol=1e-6)
        assert abs(np.linalg.det(R) - 1) < 1e-9
    return k


@pytest.mark.parametrize("version", VERSIONS, ids=lambda v: f"natnet{v[0]}.{v[1]}")
def test_motioncapture_optitrack_reads_published_poses(multicast, serve, version):
    server, streamer = serve(natnet_version=version)
    with open_mocap("optitrack", "127.0.0.1", {"port_command": server.command_port}, bodies=["cf1", "tello"]) as src:
        assert src.defined_bodies == sorted(BODIES)
        assert src.server_info.multicast and src.server_info.multicast_group == server.multicast_group
        assert src.options["interface_ip"] == "127.0.0.1"
        numbers = [assert_mocap_frame_matches(src.next_frame(1.0), streamer, set(BODIES)) for _ in range(20)]
    assert numbers == sorted(numbers) and len(set(numbers)) == 20
    assert not src.rejected


def test_motioncapture_connect_directly(multicast, serve):
    """The library itself (no wrapper): ``motioncapture.connect("optitrack", {...})`` in a child process
    (its connect holds the GIL while it waits for the server, so it cannot share a process with it)."""
    server, streamer = serve()
    script = (
        "import json, motioncapture\n"
        f"mc = motioncapture.connect('optitrack', {{'hostname': '127.0.0.1', 'port_command': '{server.command_port}',"
        " 'interface_ip': '127.0.0.1'})\n"
        "for _ in range(5):\n"
        "    mc.waitForNextFrame()\n"
        "    print(json.dumps({n: [rb.position.tolist(), [rb.rotation.w, rb.rotation.x, rb.rotation.y, rb.rotation.z]]"
        " for n, rb in mc.rigidBodies.items()}), flush=True)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=20, check=True)
    frames = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert len(frames) == 5
    for frame in frames:
        assert set(frame) == set(BODIES)
        k = streamer.by_x[frame["cf1"][0][0]]
        for name, (p, (w, x, y, z)) in frame.items():
            sent_p, sent_R = streamer.sent[k][name]
            assert p == sent_p.astype(np.float32).tolist()
            np.testing.assert_allclose(rotation_from_xyzw(x, y, z, w), sent_R, atol=1e-6)


def test_motioncapture_unicast_through_extra_destination(serve):
    """libmotioncapture 1.1 in unicast mode listens on 0.0.0.0:data_port and never registers; a fixed
    extra destination reaches it (no multicast needed)."""
    port = free_udp_port()
    server, streamer = serve(multicast_group=None, data_port=port, extra_destinations=[("127.0.0.1", port)])
    with open_mocap("optitrack", "127.0.0.1", {"port_command": server.command_port}) as src:
        assert src.server_info.multicast is False
        for _ in range(5):
            assert_mocap_frame_matches(src.next_frame(1.0), streamer, set(BODIES))


def test_motioncapture_y_up(multicast, serve):
    server, streamer = serve(up_axis="y")
    with open_mocap("optitrack", "127.0.0.1", {"port_command": server.command_port}, up_axis="y") as src:
        frame = src.next_frame(1.0)
        k = streamer.by_x[float(np.float32(frame["cf1"][0][0]))]
        for name, (p, R) in frame.items():
            np.testing.assert_allclose(p, streamer.sent[k][name][0], atol=1e-6)
            np.testing.assert_allclose(R, streamer.sent[k][name][1], atol=1e-6)


# ---------------------------------------------------------------------- (c) a lost rigid body


@pytest.mark.parametrize("lost_bodies", ["untracked", "omit"])
def test_lost_body_is_missing_for_both_clients(multicast, serve, natnet_reader, lost_bodies):
    server, streamer = serve(lost_bodies=lost_bodies)
    reader = natnet_reader(server)
    with open_mocap("optitrack", "127.0.0.1", {"port_command": server.command_port}) as src:
        assert set(src.next_frame(1.0)) == set(BODIES)
        streamer.lost = {"cf2"}
        time.sleep(0.1)
        reader.frames.clear()
        src.next_frame(1.0)  # one that may have left before the loss
        for _ in range(10):
            assert_mocap_frame_matches(src.next_frame(1.0), streamer, {"cf1", "tello"})
        reader.wait(10)
        for frame in list(reader.frames):
            ids = {rb.id_num: rb.tracking_valid for rb in frame.rigid_bodies}
            if lost_bodies == "untracked":
                assert ids == {1: True, 7: False, 12: True}
            else:
                assert ids == {1: True, 12: True}
        assert_natnet_frames_match(reader, streamer)
        streamer.lost = set()
        time.sleep(0.1)
        src.next_frame(1.0)
        assert set(src.next_frame(1.0)) == set(BODIES)


# ---------------------------------------------------------------------- (d) garbage on the command port


def test_garbage_is_counted_and_the_server_keeps_serving(multicast, serve, natnet_reader):
    server, streamer = serve(reply_rate_hz=100_000.0)
    rng = np.random.default_rng(7)
    garbage = [b"", b"\x00", b"\x00\x00\x01", struct.pack("<HH", NAT_CONNECT, 9) + b"abc"]  # short; size lies
    garbage += [rng.bytes(int(rng.integers(4, 900))) for _ in range(300)]
    garbage.append(bytes(MAX_REQUEST_BYTES + 1))  # oversized
    garbage.append(b"\xff" * 60000)  # oversized
    unknown = struct.pack("<HH", 4242, 0)  # well formed, unknown id: answered with NAT_UNRECOGNIZED_REQUEST

    def seen() -> int:
        stats = server.stats()
        return stats.requests + stats.ignored

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        for i, g in enumerate(garbage):
            s.sendto(g, ("127.0.0.1", server.command_port))
            if i % 50 == 49:  # paced, so that the kernel's receive buffer drops none of it
                deadline = time.monotonic() + 2.0
                while seen() < i + 1 and time.monotonic() < deadline:
                    time.sleep(0.005)
        s.sendto(unknown, ("127.0.0.1", server.command_port))
        s.settimeout(2.0)
        while True:  # the garbage may have made the server answer; the last reply is the one to `unknown`
            reply = s.recv(65535)
            if reply == struct.pack("<HH", 100, 0):
                break
    deadline = time.monotonic() + 2.0
    while seen() < len(garbage) + 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    stats = server.stats()
    assert stats.requests + stats.ignored == len(garbage) + 1
    assert stats.oversized == 2
    assert stats.malformed >= 4
    assert stats.unrecognized >= 1
    assert stats.internal_errors == 0
    # still serving: a new client of each kind connects and reads poses
    reader = natnet_reader(server)
    reader.wait(10)
    assert assert_natnet_frames_match(reader, streamer) > 0
    with open_mocap("optitrack", "127.0.0.1", {"port_command": server.command_port}) as src:
        assert_mocap_frame_matches(src.next_frame(1.0), streamer, set(BODIES))


def test_reply_flood_is_rate_limited(serve):
    server, _ = serve(reply_rate_hz=200.0)  # a burst of 40 replies, then 200 a second
    request = struct.pack("<HH", NAT_CONNECT, 0)
    t0 = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        for _ in range(1000):
            s.sendto(request, ("127.0.0.1", server.command_port))
        time.sleep(0.2)
    elapsed = time.monotonic() - t0
    stats = server.stats()
    assert stats.requests > 100  # (the kernel may drop some of the flood before the server reads it)
    assert stats.requests - stats.rate_limited <= 40 + 200 * elapsed + 1
    time.sleep(0.2)  # the bucket refills
    info, names, _ = query_natnet("127.0.0.1", server.command_port, 2.0)
    assert names == {v: k for k, v in BODIES.items()} and info.app_name == "Motive"


# ---------------------------------------------------------------------- (e) the mock backend; errors


def test_mock_backend_through_open_mocap():
    poses = {"cf1": pose_at("cf1", 3), "tello": pose_at("tello", 9)}
    with open_mocap("mock", options=mock_options(poses, rate_hz=200), bodies=["cf1"]) as src:
        assert src.defined_bodies == ["cf1", "tello"]
        t0 = time.monotonic()
        frames = [src.next_frame(1.0) for _ in range(10)]
        assert time.monotonic() - t0 < 1.0
        for frame in frames:
            assert set(frame) == set(poses)
            for name, (p, R) in frame.items():
                np.testing.assert_allclose(p, poses[name][0], rtol=1e-7, atol=1e-7)  # float32 of 9 digits
                np.testing.assert_allclose(R, poses[name][1], atol=1e-6)
        frame_time, frame = src.next_stamped(1.0)
        assert frame_time is None and set(frame) == set(poses)
        src.close()
        with pytest.raises(MocapError, match="mock: stopped: closed"):
            src.next_frame(0.01)


def test_mock_rejects_invalid_poses():
    """The mock passes its quaternion through: a zero or unnormalised one is rejected and counted."""
    options = {"rigid_bodies": "good(1,2,3,1,0,0,0);zero(0,0,0,0,0,0,0);long(0,0,0,2,0,0,0)", "frequency": "100"}
    with open_mocap("mock", options=options) as src:
        frame = src.next_frame(1.0)
        assert set(frame) == {"good"}
        assert src.rejected["zero"] >= 1 and src.rejected["long"] >= 1


def test_open_mocap_errors():
    with pytest.raises(ConfigError, match=r"mocap\.system: unknown motion-capture system 'optitrak'"):
        open_mocap("optitrak", "127.0.0.1")
    with pytest.raises(ConfigError, match=r"mocap\.options\.port_comand: optitrack reads no such option"):
        open_mocap("optitrack", "127.0.0.1", {"port_comand": 1510})
    with pytest.raises(ConfigError, match=r"mocap\.host: optitrack needs a host"):
        open_mocap("optitrack")
    with pytest.raises(ConfigError, match=r"mocap\.bodies: mock has no rigid body cf9 \(it has: cf1\)"):
        open_mocap("mock", options=mock_options({"cf1": pose_at("cf1", 0)}), bodies=["cf9"])
    with pytest.raises(ConfigError, match=r"mocap\.bodies: rigid-body name 'a;b'"):
        mock_options({"a;b": pose_at("cf1", 0)})
    with pytest.raises(ConfigError, match=r"mocap\.bodies: rigid-body name"):
        mock_options({"x" * 100: pose_at("cf1", 0)})
    with pytest.raises(ConfigError, match="not a rotation"):
        mock_options({"cf1": ([0, 0, 0], 2 * np.eye(3))})


def test_silent_or_absent_host_fails_within_the_timeout(serve):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        t0 = time.monotonic()
        with pytest.raises(
            MocapConnectError, match=rf"optitrack at 127\.0\.0\.1:{silent.getsockname()[1]}: no NAT_SERVERINFO"
        ):
            open_mocap("optitrack", "127.0.0.1", {"port_command": silent.getsockname()[1]}, connect_timeout_s=0.5)
        assert time.monotonic() - t0 < 1.5
    with pytest.raises(MocapConnectError, match="nothing listens there"):
        open_mocap("optitrack", "127.0.0.1", {"port_command": free_udp_port()}, connect_timeout_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(MocapConnectError, match=r"vicon at 127\.0\.0\.1 did not answer within 0\.5 s"):
        open_mocap("vicon", "127.0.0.1", connect_timeout_s=0.5)  # its connect loops forever: the worker is killed
    assert time.monotonic() - t0 < 2.0
    server, _ = serve()
    with pytest.raises(ConfigError, match=r"mocap\.bodies: optitrack at 127\.0\.0\.1:\d+ has no rigid body cf9"):
        open_mocap("optitrack", "127.0.0.1", {"port_command": server.command_port}, bodies=["cf1", "cf9"])


def test_a_stopped_stream_times_out(multicast, serve):
    """waitForNextFrame blocks for ever on a silent stream; next_frame does not."""
    server, streamer = serve()
    with open_mocap("optitrack", "127.0.0.1", {"port_command": server.command_port}) as src:
        src.next_frame(1.0)
        streamer.stop()
        time.sleep(0.05)
        t0 = time.monotonic()
        with pytest.raises(MocapTimeout, match=r"no frame within 0\.2 s"):
            for _ in range(5):  # at most the frames already under way, then nothing
                src.next_frame(0.2)
        assert time.monotonic() - t0 < 1.0
        assert src.next_stamped(0.05) is None


# ---------------------------------------------------------------------- the server's own checks


def test_server_validation():
    with pytest.raises(ConfigError, match="share streaming id"):
        NatNetServer({"a": 1, "b": 1}, command_port=0)
    with pytest.raises(ConfigError, match="UTF-8 bytes"):
        NatNetServer({"x" * 256: 1}, command_port=0)
    with pytest.raises(ConfigError, match="not one of"):
        NatNetServer({"a": 1}, command_port=0, natnet_version=(2, 9))
    with pytest.raises(ConfigError, match="not a multicast address"):
        NatNetServer({"a": 1}, command_port=0, multicast_group="10.0.0.1")
    with NatNetServer({"a": 1}, command_port=0, data_port=free_udp_port()) as server:
        with pytest.raises(ConfigError, match=r"unknown rigid bodies \['b'\]"):
            server.publish(1, 0.0, {"b": ([0, 0, 0], np.eye(3))})
        with pytest.raises(ConfigError, match="not a rotation"):
            server.publish(1, 0.0, {"a": ([0, 0, 0], np.diag([1.0, 1.0, -1.0]))})
        with pytest.raises(ConfigError, match="not finite"):
            server.publish(1, 0.0, {"a": ([0, np.nan, 0], np.eye(3))})
        with pytest.raises(ConfigError, match="frame_number"):
            server.publish(-1, 0.0, {})
        assert server.publish(1, 0.0, {}) == 1  # every body lost: still a frame


def test_own_decoders_read_the_server(serve):
    server, _ = serve(natnet_version=(4, 1))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(1.0)
        s.connect(("127.0.0.1", server.command_port))
        s.send(struct.pack("<HH", NAT_CONNECT, 0))
        info = parse_server_info(s.recv(65535))
        assert info.natnet_version == (4, 1, 0, 0) and info.data_port == server.data_port
        s.send(struct.pack("<HHi", NAT_REQUEST_MODELDEF, 4, 0))  # a mask without rigid bodies
        assert parse_model_definitions(s.recv(65535), info.natnet_version) == {}


def test_unicast_clients_are_bounded_held_off_and_expire():
    with NatNetServer(
        BODIES,
        command_port=0,
        data_port=free_udp_port(),
        multicast_group=None,
        max_clients=2,
        unicast_holdoff_s=0.2,
        unicast_timeout_s=0.3,
    ) as server:
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
        try:
            for s in socks:
                s.bind(("127.0.0.1", 0))
                s.settimeout(0.05)
            socks[0].sendto(struct.pack("<HH", NAT_CONNECT, 0), ("127.0.0.1", server.command_port))
            assert socks[0].recv(65535)[:2] == b"\x01\x00"  # NAT_SERVERINFO
            for s in socks[1:]:
                s.sendto(struct.pack("<HH", NAT_KEEPALIVE, 0), ("127.0.0.1", server.command_port))
            time.sleep(0.05)
            assert len(server.clients()) == 2 and server.stats().clients_refused == 1
            assert server.publish(1, 0.01, {}) == 1  # the keep-alive client at once; the connected one held off
            assert socks[1].recv(65535)[:2] == b"\x07\x00"
            time.sleep(0.2)
            assert server.publish(2, 0.02, {}) == 2
            time.sleep(0.35)  # all silent past the timeout
            assert server.publish(3, 0.03, {}) == 0 and server.clients() == []
        finally:
            for s in socks:
                s.close()
