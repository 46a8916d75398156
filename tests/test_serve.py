"""Websocket policy server: wire format, bad input, episodes, concurrency and shutdown (linear reference policy)."""

from __future__ import annotations

import http.client
import threading
import time

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus

from echo_vla.serve import (
    BackgroundServer,
    LinearPolicyService,
    PolicyClient,
    ProtocolError,
    RemotePolicy,
    ServerConfig,
    ServerError,
    pack,
    unpack,
)
from echo_vla.serve.reference import LinearSession


def libero_obs(seed: int = 0, prompt: str = "put the bowl on the plate") -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8),  # float64, as numpy makes it; the server casts
        "prompt": prompt,
    }


def openpi_pack(obj) -> bytes:
    """The exact encoding of openpi_client.msgpack_numpy (bytes header keys, dtype.str, tuple shape)."""

    def default(o):
        if isinstance(o, np.ndarray):
            return {b"__ndarray__": True, b"data": o.tobytes(), b"dtype": o.dtype.str, b"shape": o.shape}
        if isinstance(o, np.generic):
            return {b"__npgeneric__": True, b"data": o.item(), b"dtype": o.dtype.str}
        return o

    return msgpack.packb(obj, default=default)


@pytest.fixture()
def service():
    return LinearPolicyService(horizon=10, action_dim=7, seed=0)


@pytest.fixture()
def server(service):
    with BackgroundServer(service, ServerConfig(port=0, max_message_bytes=2 * 2**20)) as srv:
        yield srv


def expected_actions(service: LinearPolicyService, obs: dict, step: int) -> np.ndarray:
    cast = service.spec.validate(obs)
    return np.tanh(service.weight @ service.features(cast, step)).reshape(service.horizon, service.action_dim)


# ------------------------------------------------------------------------------------------------ codec
@pytest.mark.parametrize("dtype", ["uint8", "int16", "int64", "float16", "float32", ">f8", "bool"])
def test_codec_roundtrip_dtypes(dtype):
    x = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
    out = unpack(pack({"x": x, "s": np.float32(1.5), "n": [1, "a"]}))
    assert out["x"].shape == (2, 3, 4) and out["x"].dtype == np.dtype(dtype).newbyteorder("=")
    np.testing.assert_array_equal(out["x"], x)
    assert out["s"] == np.float32(1.5) and out["s"].dtype == np.float32
    assert out["n"] == [1, "a"]


def test_codec_reads_openpi_encoding():
    obs = libero_obs(3)
    out = unpack(openpi_pack(obs))
    np.testing.assert_array_equal(out["observation/image"], obs["observation/image"])
    np.testing.assert_array_equal(out["observation/state"], obs["observation/state"])
    assert out["prompt"] == obs["prompt"]


@pytest.mark.parametrize(
    ("frame", "needle"),
    [
        (b"\xc1", "malformed msgpack"),
        (b"\x92\x01", "malformed msgpack"),
        (pack({"x": 1}) + b"\x00", "malformed msgpack"),
        (msgpack.packb({"a": {b"__ndarray__": True, b"data": b"abc", b"dtype": "<f4", b"shape": [1]}}), "needs 4"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}), "'|O'"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "V8", b"shape": [1]}), "'V8'"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 20, b"dtype": "<U5", b"shape": [1]}), "'<U5'"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}), "non-negative"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [1] * 9}), "at most 8"),
        (msgpack.packb({b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}), "does not fit"),
        (msgpack.packb({1: 2}), "malformed msgpack"),
    ],
)
def test_codec_rejects(frame, needle):
    with pytest.raises(ProtocolError, match=None) as err:
        unpack(frame)
    assert needle in str(err.value)


def test_hostile_containers_are_refused_before_anything_is_built():
    """Defect 1: millions of empty maps in one frame took GBs and seconds; now the header walk refuses them."""
    import tracemalloc

    n = 2 * 2**20
    hostile = b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n  # array32 of 2M empty maps
    many = b"\xdc" + (1000).to_bytes(2, "big") + (b"\x9f" + b"\x80" * 15) * 1000  # 1000 small arrays, 16000 items
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError, match="more than 10000 msgpack elements .*array of 2097152 elements"):
            unpack(hostile)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20  # nothing the size of the frame's contents was allocated
    with pytest.raises(ProtocolError, match="more than 10000 msgpack elements"):
        unpack(many)
    with pytest.raises(ProtocolError, match="deeper than 16 levels"):
        unpack(b"\x91" * 17 + b"\x00")
    assert unpack(b"\x91" * 16 + b"\x00") == [[[[[[[[[[[[[[[[0]]]]]]]]]]]]]]]]
    with pytest.raises(ProtocolError, match="declares 100 elements but only 3 bytes"):
        unpack(b"\xdc\x00\x64\x01\x02\x03")  # a count larger than the frame could hold
    with pytest.raises(ProtocolError, match="extension types"):
        unpack(msgpack.packb(msgpack.ExtType(1, b"x")))
    assert unpack(openpi_pack(libero_obs(0)))["prompt"] == "put the bowl on the plate"


def test_hostile_frame_gets_an_error_and_the_connection_stays_usable(server):
    n = 2**20
    with PolicyClient(server.url) as client:
        with pytest.raises(ServerError, match="more than 10000 msgpack elements"):
            client.send_raw(b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n)
        assert client.infer(libero_obs(0))["step"] == 0


def test_codec_refuses_to_send_object_arrays():
    with pytest.raises(ValueError, match="dtype object"):
        pack({"x": np.array([object()])})


# ------------------------------------------------------------------------------------------ wire + spec
def test_metadata_and_actions_match_the_policy(server, service):
    obs = libero_obs(1)
    with PolicyClient(server.url) as client:
        assert client.metadata["action_horizon"] == 10 and client.metadata["action_dim"] == 7
        assert client.metadata["observation_spec"]["arrays"]["observation/image"]["shape"] == [224, 224, 3]
        first = client.infer(obs)
        second = client.infer(obs)
    assert first["actions"].dtype == np.float32 and first["actions"].shape == (10, 7)
    np.testing.assert_allclose(first["actions"], expected_actions(service, obs, 0), rtol=1e-6, atol=1e-6)
    # the step feature moves the actions; the same episode continues on the same connection
    np.testing.assert_allclose(second["actions"], expected_actions(service, obs, 1), rtol=1e-6, atol=1e-6)
    assert second["episode_id"] == first["episode_id"] and (first["step"], second["step"]) == (0, 1)
    assert set(first["server_timing"]) == {"infer_ms"}
    assert set(second["server_timing"]) == {"infer_ms", "prev_total_ms"}
    assert second["server_timing"]["prev_total_ms"] >= first["server_timing"]["infer_ms"]


def test_openpi_encoded_frames_are_served(server, service):
    obs = libero_obs(2)
    with PolicyClient(server.url) as client:
        reply = client.send_raw(openpi_pack(obs))
    np.testing.assert_allclose(reply["actions"], expected_actions(service, obs, 0), rtol=1e-6, atol=1e-6)


def test_healthz(server):
    conn = http.client.HTTPConnection("127.0.0.1", server.server.port, timeout=5)
    conn.request("GET", "/healthz")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.read() == b"ok\n"


def _bad_frames() -> list[tuple[object, str]]:
    good = libero_obs(0)
    wrong_dtype = dict(good, **{"observation/image": good["observation/image"].astype(np.float32)})
    wrong_width = dict(good, **{"observation/image": good["observation/image"].astype(np.uint16)})
    wrong_shape = dict(good, **{"observation/state": np.zeros(7)})
    nan_state = dict(good, **{"observation/state": np.full(8, np.nan)})
    no_state = {k: v for k, v in good.items() if k != "observation/state"}
    return [
        (b"\x93\x01", "malformed msgpack"),
        ("hello", "expected a binary msgpack frame"),
        (pack([1, 2, 3]), "must be a msgpack map"),
        (pack(no_state), "missing key(s) ['observation/state']"),
        (pack(wrong_dtype), "'observation/image' has dtype float32, expected uint8"),
        (pack(wrong_width), "'observation/image' has dtype uint16"),
        (pack(wrong_shape), "'observation/state' has shape [7], expected [8]"),
        (pack(nan_state), "NaN"),
        (pack(dict(good, prompt=3)), "'prompt' must be a string"),
        (pack(dict(good, reset="yes")), "'reset' must be a boolean"),
        (pack(dict(good, episode_id=[1])), "'episode_id' must be a string or an integer"),
        (pack({"episode_end": {"success": 1}}), "'episode_end.success' must be a boolean"),
        (pack({"episode_end": {"success": True}}), "no episode is running"),
    ]


def test_bad_input_gets_named_errors_and_writes_nothing(server, service):
    good = libero_obs(0)
    with PolicyClient(server.url) as client:
        for frame, needle in _bad_frames():
            with pytest.raises(ServerError) as err:
                client.send_raw(frame)
            assert needle in str(err.value), (needle, str(err.value))
        # the connection is still usable, and none of the failures started an episode or left a record
        ok = client.infer(good)
        assert ok["step"] == 0
        with pytest.raises(ServerError, match="has shape"):
            client.infer(dict(good, **{"observation/state": np.zeros(3)}))
        summary = client.end_episode(True)
    assert summary["committed"] == 1 and summary["steps"] == 1
    assert [r["step"] for r in service.committed] == [0]
    assert server.server.stats["errors"] == len(_bad_frames()) + 1


def test_huge_message_closes_that_connection_only(server):
    with PolicyClient(server.url) as client:
        client._ws.send(pack({"blob": b"\x00" * (3 * 2**20)}))
        with pytest.raises(ConnectionClosed) as err:
            client._ws.recv()
    assert err.value.rcvd is not None and err.value.rcvd.code == 1009
    assert "message too big" in str(err.value) or "over size limit" in str(err.value)
    with PolicyClient(server.url) as again:  # the server is still up
        assert again.infer(libero_obs(0))["actions"].shape == (10, 7)


def test_api_key(service):
    with BackgroundServer(service, ServerConfig(port=0, api_key="s3cret")) as srv:
        with pytest.raises(InvalidStatus) as err:
            PolicyClient(srv.url, api_key="wrong")
        assert err.value.response.status_code == 401 and b"invalid API key" in err.value.response.body
        with pytest.raises(InvalidStatus) as err:
            PolicyClient(srv.url)
        assert err.value.response.status_code == 401 and b"missing API key" in err.value.response.body
        with PolicyClient(srv.url, api_key="s3cret") as client:
            assert client.infer(libero_obs(0))["actions"].shape == (10, 7)
        assert srv.server.stats["rejected"] == 2


def test_idle_connections_are_closed_and_free_their_slots(service):
    """Defect 2: quiet connections held every slot for good; now they time out and the limit is a setting."""
    config = ServerConfig(port=0, max_connections=3, idle_timeout_s=1.0)
    with BackgroundServer(service, config) as srv:
        idle = [PolicyClient(srv.url) for _ in range(2)]
        with PolicyClient(srv.url) as busy:
            with pytest.raises(InvalidStatus) as err:  # the limit holds while the idle ones are still open
                PolicyClient(srv.url)
            assert err.value.response.status_code == 503
            assert b"too many connections (limit 3)" in err.value.response.body
            for k in range(30):  # a client that keeps sending is never timed out (0.05 s gaps)
                assert busy.infer(libero_obs(k))["step"] == k
                time.sleep(0.05)
            deadline = time.monotonic() + 30
            while srv.server.stats["idle_closed"] < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert srv.server.stats["idle_closed"] == 2
            assert busy.infer(libero_obs(30))["step"] == 30
            for client in idle:
                with pytest.raises(ConnectionClosed) as closed:
                    client._ws.recv()
                assert closed.value.rcvd.code == 1000 and "idle timeout" in closed.value.rcvd.reason
            with PolicyClient(srv.url) as late:  # the freed slots take new robots
                assert late.infer(libero_obs(1))["step"] == 0


# ------------------------------------------------------------------------------------------- episodes
def test_episode_boundaries_commit_and_discard(server, service):
    with PolicyClient(server.url) as client:
        a = client.infer(libero_obs(0, "task a"))
        client.infer(libero_obs(1, "task a"))
        b = client.infer(libero_obs(2, "task b"))  # prompt change: a ends unsuccessful (discarded)
        assert b["episode_id"] != a["episode_id"] and b["step"] == 0
        c = client.infer(dict(libero_obs(3, "task b"), reset=True))
        assert c["episode_id"] != b["episode_id"]
        d = client.infer(dict(libero_obs(4, "task b"), episode_id=7))
        e = client.infer(dict(libero_obs(5, "task b"), episode_id=7))
        assert d["episode_id"] == e["episode_id"] != c["episode_id"] and d["episode_id"].endswith("/7")
        summary = client.end_episode(True)
        assert summary == {"committed": 2, "discarded": 0, "episode_id": d["episode_id"], "success": True, "steps": 2}
        client.infer(libero_obs(6, "task c"))
        assert client.end_episode(False)["discarded"] == 1
        client.infer(libero_obs(7, "task d"))  # left open: the disconnect discards it
    assert [(r["episode_id"], r["step"]) for r in service.committed] == [(d["episode_id"], 0), (d["episode_id"], 1)]


def test_two_clients_have_separate_episodes(server, service):
    with PolicyClient(server.url) as one, PolicyClient(server.url) as two:
        r1 = one.infer(dict(libero_obs(0), episode_id=1))
        r2 = two.infer(dict(libero_obs(0), episode_id=1))
        assert r1["episode_id"] != r2["episode_id"]  # same client-side id, different robots
        np.testing.assert_array_equal(r1["actions"], r2["actions"])
        assert one.end_episode(True)["committed"] == 1
    assert len(service.committed) == 1


class SlowSession(LinearSession):
    def infer(self, obs):
        if obs["prompt"] == "slow":
            self.service.slow_started.set()
            self.service.release.wait(10)
        return super().infer(obs)


class SlowService(LinearPolicyService):
    def __init__(self) -> None:
        super().__init__()
        self.slow_started, self.release = threading.Event(), threading.Event()

    def open_session(self):
        return SlowSession(self)


def test_slow_inference_does_not_stall_other_clients():
    service = SlowService()
    with BackgroundServer(service, ServerConfig(port=0, workers=2)) as srv:
        slow_reply: dict = {}
        with PolicyClient(srv.url) as slow, PolicyClient(srv.url) as fast:
            t = threading.Thread(target=lambda: slow_reply.update(slow.infer(libero_obs(0, "slow"))))
            t.start()
            assert service.slow_started.wait(10)
            for i in range(5):  # served while the slow request is still computing
                assert fast.infer(libero_obs(i, "fast"))["step"] == i
            assert not slow_reply
            service.release.set()
            t.join(10)
        assert slow_reply["actions"].shape == (10, 7)


def test_graceful_shutdown_finishes_in_flight_request():
    service = SlowService()
    srv = BackgroundServer(service, ServerConfig(port=0, workers=2)).start()
    slow, idle = PolicyClient(srv.url), PolicyClient(srv.url)
    idle.infer(libero_obs(0, "idle episode"))
    replies: list = []
    t = threading.Thread(target=lambda: replies.append(slow.infer(libero_obs(0, "slow"))))
    t.start()
    assert service.slow_started.wait(10)
    stopper = threading.Thread(target=srv.stop)
    stopper.start()
    time.sleep(0.3)  # let the shutdown begin while the request is in flight
    service.release.set()
    t.join(10)
    stopper.join(30)
    assert replies and replies[0]["actions"].shape == (10, 7)  # the in-flight request was answered
    for client in (slow, idle):
        with pytest.raises(ConnectionClosed) as err:
            client.infer(libero_obs(1, "slow"))
        assert err.value.rcvd is not None and err.value.rcvd.code == 1001
    assert service.closed and service.committed == []  # unfinished episodes are never committed
    with pytest.raises(OSError):
        PolicyClient(srv.url, open_timeout=2)


# ---------------------------------------------------------------------------------------------- client
def test_remote_policy_replays_chunks(server, service):
    policy = RemotePolicy(server.url, replan_steps=4)
    policy.reset("open the drawer")
    rng = np.random.default_rng(0)
    actions = []
    for _ in range(10):
        obs = {"state": rng.standard_normal(8).astype(np.float32),
               "image": np.full((128, 160, 3), 9, np.uint8), "wrist_image": np.zeros((224, 224, 3), np.uint8)}
        actions.append(policy(obs))
    assert policy.requests == 3  # steps 0, 4, 8
    assert all(a.shape == (7,) for a in actions)
    summary = policy.end_episode(True)
    assert summary["committed"] == 3 and summary["steps"] == 3
    policy.close()



# ------------------------------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("race", [False, True])
def test_serve_on_a_busy_port_is_one_line(monkeypatch, race):
    """Defect 8: ``echo-vla serve --port <busy>`` printed a 62-line traceback."""
    import socket

    from typer.testing import CliRunner

    from echo_vla.cli import app

    if race:  # the port is taken after the early check, while the model loads: the bind itself reports it
        monkeypatch.setattr("echo_vla.serve.server.check_port_free", lambda host, port: None)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        res = CliRunner().invoke(app, ["serve", "--policy", "linear", "--port", str(port)])
    assert res.exit_code == 1, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    assert lines[0].startswith(f"echo-vla serve: error: cannot listen on 127.0.0.1:{port}: ")
    assert "in use" in lines[0] and "--port 0" in lines[0]


@pytest.mark.parametrize("args, message", [
    (["--policy", "linear", "--camera", "observation.images.cam0=image"],
     "--camera do(es) not apply to the linear reference policy"),
    (["--policy", "linear", "--judge", "client", "--memory", "m"],
     "--memory, --judge do(es) not apply to the linear reference policy"),
    (["--policy", "runs/no-such-policy", "--device", "cpu"], "--device do(es) not apply to a TinyPi0 checkpoint"),
    (["--policy", "runs/no-such-policy", "--variant", "vanilla", "--pathway", "p"],
     "--pathway does not apply to the vanilla variant"),
    (["--policy", "runs/no-such-policy", "--variant", "vanilla", "--memory", "m"], "--memory needs --hae"),
    (["--policy", "runs/no-such-policy", "--variant", "vanilla", "--hae", "h"],
     "--hae with the vanilla variant only encodes the memories it records"),
    (["--policy", "runs/no-such-policy", "--variant", "vanilla", "--judge", "client"],
     "--judge decides which observations become memories"),
    (["--policy", "runs/no-such-policy", "--variant", "short_term", "--hae", "h", "--commit-judge", "gripper"],
     "--commit-judge decides which episodes reach the memory bank: it needs --memory"),
    (["--policy", "runs/no-such-policy", "--variant", "bogus"], "unknown variant 'bogus'"),
    (["--policy", "lerobot:nobody/policy", "--variant", "vanilla", "--admit-after-ms", "5"],
     "--admit-after-ms do(es) not apply to lerobot: policies"),
])
def test_serve_flags_that_do_not_apply_are_one_line_errors(args, message):
    """Each is refused before anything loads, in one line (exit code 2), never ignored."""
    from typer.testing import CliRunner

    from echo_vla.cli import app

    res = CliRunner().invoke(app, ["serve", "--port", "0", *args])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("echo-vla serve: error: ") and message in lines[0], res.output


def test_serve_lerobot_without_lerobot_says_how_to_get_it():
    pytest.importorskip("websockets")
    try:
        import lerobot  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("LeRobot is installed here: tests/lerobot_integration/test_lerobot_serve.py serves it")
    from typer.testing import CliRunner

    from echo_vla.cli import app

    res = CliRunner().invoke(app, ["serve", "--port", "0", "--policy", "lerobot:nobody/policy", "--variant", "vanilla"])
    assert res.exit_code == 2, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("echo-vla serve: error: ")]
    assert len(errors) == 1 and "LeRobot is not installed: it needs Python >= 3.12" in errors[0], res.output


# --------------------------------------------------------------------- episodes without client help
def pose(x: float, width: float = 0.078, seed: int = 0) -> np.ndarray:
    """A LIBERO-layout state: hand position (x moves), axis-angle, finger joints (+w/2, -w/2)."""
    jitter = np.random.default_rng(seed).normal(0, 0.002, 3)
    return np.array([x + jitter[0], 0.1 + jitter[1], 1.1 + jitter[2], np.pi, 0.0, 0.0, width / 2, -width / 2])


def test_start_pose_return_starts_a_new_episode(server, service):
    """openpi's client never resets: a jump back to the start pose is the next trial."""
    prompt = "put the bowl on the plate"
    with PolicyClient(server.url) as client:
        assert client.metadata["episode_boundaries"]["start_pose"] is True
        first = client.infer({**libero_obs(0, prompt), "observation/state": pose(0.0, seed=0)})
        assert first["episode_start"] == {"reason": "first", "previous": None}
        replies = [client.infer({**libero_obs(k, prompt), "observation/state": pose(0.04 * k, seed=k)})
                   for k in range(1, 6)]
        assert all("episode_start" not in r for r in replies) and replies[-1]["step"] == 5
        back = client.infer({**libero_obs(9, prompt), "observation/state": pose(0.0, seed=9)})  # 20 cm jump home
        assert back["step"] == 0 and back["episode_id"] != first["episode_id"]
        assert back["episode_start"]["reason"] == "start_pose"
        prev = back["episode_start"]["previous"]
        assert (prev["episode_id"], prev["steps"], prev["success"], prev["discarded"]) == (first["episode_id"], 6,
                                                                                          False, 6)
        slow = [client.infer({**libero_obs(k, prompt), "observation/state": pose(0.01 * k, seed=k)})
                for k in range(1, 6)]  # back to the start slowly (2 cm steps): a robot moving, not a reset
        assert [r["step"] for r in slow] == [1, 2, 3, 4, 5]
        home = client.infer({**libero_obs(0, prompt), "observation/state": pose(0.0, seed=3)})
        assert home["step"] == 6  # 1 cm away from the last state: no jump, no boundary
        other = client.infer({**libero_obs(0, "open the drawer"), "observation/state": pose(0.0, seed=4)})
        assert other["episode_start"]["reason"] == "prompt" and other["episode_start"]["previous"]["steps"] == 7
    assert service.committed == []  # no judge here: episodes ended by a boundary are discarded


def test_idle_gap_starts_a_new_episode_and_clients_that_manage_episodes_are_left_alone(service):
    from echo_vla.serve.session import BoundaryConfig

    config = ServerConfig(port=0, boundaries=BoundaryConfig(idle_gap_s=0.3))
    with BackgroundServer(service, config) as srv:
        with PolicyClient(srv.url) as client:
            a = client.infer(libero_obs(0))
            assert client.infer(libero_obs(1))["step"] == 1
            time.sleep(0.5)
            b = client.infer(libero_obs(2))
            assert b["episode_start"]["reason"] == "idle_gap" and b["episode_start"]["previous"]["episode_id"] == \
                a["episode_id"]
        with PolicyClient(srv.url) as managed:  # sends reset: its own boundaries only
            managed.infer({**libero_obs(0), "observation/state": pose(0.0), "reset": True})
            for k in range(1, 5):
                managed.infer({**libero_obs(k), "observation/state": pose(0.04 * k)})
            time.sleep(0.5)
            back = managed.infer({**libero_obs(9), "observation/state": pose(0.0, seed=1)})
            assert back["step"] == 5 and "episode_start" not in back
    with BackgroundServer(service, ServerConfig(port=0, boundaries=BoundaryConfig(start_pose=False))) as srv:
        with PolicyClient(srv.url) as client:
            for k in range(5):
                client.infer({**libero_obs(k), "observation/state": pose(0.04 * k)})
            assert client.infer({**libero_obs(9), "observation/state": pose(0.0, seed=1)})["step"] == 5
    with pytest.raises(ValueError, match="idle_gap_s must be > 0"):
        BoundaryConfig(idle_gap_s=0)


class PlainSession:
    """A ServedPolicy with only the three required methods (no suspend_episode)."""

    def __init__(self, service: LinearPolicyService) -> None:
        self.inner = LinearSession(service)

    def start_episode(self, episode_key, prompt):
        self.inner.start_episode(episode_key, prompt)

    def infer(self, obs):
        return self.inner.infer(obs)

    def end_episode(self, success):
        return self.inner.end_episode(success)


def test_a_policy_without_suspend_still_switches_episodes_and_reports_the_previous_one():
    class PlainService(LinearPolicyService):
        def open_session(self):
            return PlainSession(self)

    with BackgroundServer(PlainService(), ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        a = client.infer(libero_obs(0, "task a"))
        client.infer(libero_obs(1, "task a"))
        b = client.infer(libero_obs(2, "task b"))
    assert b["episode_start"]["reason"] == "prompt"
    assert b["episode_start"]["previous"] == {"committed": 0, "discarded": 2, "episode_id": a["episode_id"],
                                              "success": False, "steps": 2}
