import threading
import time

import msgpack
import numpy as np
import pytest
import websockets.sync.client as wsc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from traj2action import constants as C
from traj2action.robot import control_loop as L
from traj2action.robot.kinematic import KinematicRobot
from traj2action.serve.client import PolicyClient, ServerError
from traj2action.serve.protocol import ObservationSpec, ProtocolError, pack, unpack
from traj2action.serve.server import BackgroundServer, PolicyServer, ServerConfig

H = 6
METADATA = {"action_horizon": H, "cameras": list(C.CAMERAS)}


def known_policy(obs):
    """Moves +x 5 mm per step; the trajectory echoes the state so tests can check what arrived."""
    a = np.tile(np.array([0.005, 0, 0, 0, 0, 0, -1], np.float32), (H, 1))
    traj = np.asarray(obs[C.STATE][:3], np.float32) + np.cumsum(a[:, :3], axis=0)
    return {"action": a, "trajectory": traj}


def make_obs(size=16):
    return {
        f"{C.IMAGE_PREFIX}left": np.zeros((size, size, 3), np.uint8),
        f"{C.IMAGE_PREFIX}ego": np.full((size, size, 3), 7, np.uint8),
        C.STATE: np.arange(8, dtype=np.float32),
        C.TRAJECTORY_STATE: np.arange(3, dtype=np.float32),
        C.TASK: "pick up the water bottle",
    }


@pytest.fixture(scope="module")
def port():
    cfg = ServerConfig(host="127.0.0.1", port=0, max_message_bytes=200_000)
    with BackgroundServer(PolicyServer(known_policy, METADATA, config=cfg)) as p:
        yield p


def test_codec_round_trip_and_matches_openpi_msgpack_numpy():
    msgpack_numpy = pytest.importorskip("openpi_client.msgpack_numpy")

    obj = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.int64(5), "s": "x", "n": [1, 2.5]}
    ours = pack(obj)
    assert ours == msgpack_numpy.packb(obj)
    back = unpack(msgpack_numpy.packb(obj))
    np.testing.assert_array_equal(back["a"], obj["a"])
    assert back["b"] == 5 and back["b"].dtype == np.int64 and back["s"] == "x"
    np.testing.assert_array_equal(msgpack_numpy.unpackb(ours)["a"], obj["a"])


@pytest.mark.parametrize(
    "frame, words",
    [
        (b"\xc1", "undecodable"),
        (
            msgpack.packb({b"__ndarray__": True, b"data": b"abc", b"dtype": "<f4", b"shape": [2]}),
            "undecodable",
        ),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}), "dtype"),
        ("text", "binary"),
    ],
)
def test_unpack_rejects_bad_frames(frame, words):
    with pytest.raises(ProtocolError, match=words):
        unpack(frame)


def test_spec_names_every_bad_field():
    obs = make_obs()
    del obs[f"{C.IMAGE_PREFIX}ego"]
    obs[C.STATE] = np.zeros(7, np.float32)
    obs[C.TRAJECTORY_STATE] = np.array([np.nan, 0, 0], np.float32)
    obs[C.TASK] = 3
    with pytest.raises(ProtocolError) as e:
        ObservationSpec().check(obs)
    for words in ("observation.images.ego: missing", "observation.state: expected", "NaN", "task: missing"):
        assert words in str(e.value)


def test_stock_openpi_client_talks_to_our_server(port):
    stock = pytest.importorskip("openpi_client.websocket_client_policy")  # installed with --no-deps

    client = stock.WebsocketClientPolicy(host="127.0.0.1", port=port)
    assert client.get_server_metadata() == METADATA
    out = client.infer(make_obs())
    assert out["action"].shape == (H, 7) and out["action"].dtype == np.float32
    np.testing.assert_allclose(out["trajectory"][0], [0.005, 1, 2], rtol=1e-6)
    assert out["server_timing"]["infer_ms"] >= 0
    out2 = client.infer(make_obs())
    assert "prev_total_ms" in out2["server_timing"]
    with pytest.raises(RuntimeError, match=r"observation\.state"):
        client.infer({k: v for k, v in make_obs().items() if k != C.STATE})
    # the connection survives an error reply
    assert client.infer(make_obs())["action"].shape == (H, 7)


def test_oversized_message_gets_an_error_and_the_connection_lives(port):
    with PolicyClient(f"127.0.0.1:{port}") as client:
        with pytest.raises(ServerError, match="max_message_bytes"):
            client.infer(make_obs(size=200))
        assert client.infer(make_obs())["action"].shape == (H, 7)


def test_openpi_prompt_key_is_accepted_as_the_task(port):
    obs = make_obs()
    obs["prompt"] = obs.pop(C.TASK)
    with PolicyClient(f"127.0.0.1:{port}") as client:
        assert client.infer(obs)["action"].shape == (H, 7)


def test_frame_beyond_the_hard_limit_closes_only_that_connection(port):
    import websockets

    with wsc.connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
        ws.recv()
        ws.send(b"\x00" * 900_000)  # > hard_limit_factor x max_message_bytes
        with pytest.raises(websockets.ConnectionClosed) as e:
            ws.recv(timeout=10)
        assert e.value.rcvd.code == 1009
    with PolicyClient(f"127.0.0.1:{port}") as client:
        assert client.infer(make_obs())["action"].shape == (H, 7)


def test_health_check(port):
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
        assert r.status == 200


def test_client_disconnect_mid_request_does_not_hurt_others():
    started, release = threading.Event(), threading.Event()

    def slow(obs):
        if obs[C.TASK] == "slow":
            started.set()
            release.wait(5)
        return known_policy(obs)

    with BackgroundServer(PolicyServer(slow, config=ServerConfig(host="127.0.0.1", port=0))) as p:
        with wsc.connect(f"ws://127.0.0.1:{p}") as ws:
            ws.recv()
            ws.send(pack({**make_obs(), C.TASK: "slow"}))
            assert started.wait(5)
        release.set()
        with PolicyClient(f"127.0.0.1:{p}") as client:
            assert client.infer(make_obs())["action"].shape == (H, 7)


def test_policy_exception_is_an_error_reply(port):
    def broken(obs):
        raise RuntimeError("model exploded")

    server = PolicyServer(broken, config=ServerConfig(host="127.0.0.1", port=0))
    with BackgroundServer(server) as p, PolicyClient(f"127.0.0.1:{p}") as client:
        with pytest.raises(ServerError, match="model exploded"):
            client.infer(make_obs())
        assert server.errors == 1


def test_unsendable_policy_output_is_an_error_reply():
    server = PolicyServer(lambda obs: {"action": object()}, config=ServerConfig(host="127.0.0.1", port=0))
    with BackgroundServer(server) as p, PolicyClient(f"127.0.0.1:{p}") as client:
        with pytest.raises(ServerError, match="cannot be sent"):
            client.infer(make_obs())
        with pytest.raises(ServerError, match="cannot be sent"):
            client.infer(make_obs())


def test_unreachable_server_is_a_clear_error():
    with pytest.raises(ConnectionError, match="cannot reach"):
        PolicyClient("127.0.0.1:1", open_timeout_s=2)


def test_serve_client_control_loop_end_to_end(port):
    with PolicyClient(f"127.0.0.1:{port}") as client:
        rec = L.run_episode(KinematicRobot(), client, execute_steps=3, max_steps=9, realtime=False, task="t")
    assert rec.stop_reason == L.MAX_STEPS
    np.testing.assert_allclose(rec.ee_path[-1, 0] - rec.ee_path[0, 0], 9 * 0.005, atol=1e-6)
    assert rec.chunks[0].trajectory.shape == (H, 3)


values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=24) | st.binary(max_size=12), inner, max_size=5)
    ),
    max_leaves=12,
)
arrayish = st.fixed_dictionaries(
    {
        b"__ndarray__": st.booleans(),
        b"data": st.binary(max_size=64),
        b"dtype": st.sampled_from(["<f4", "|u1", "<i8", "|O", "V8", "zz", "<c8"]),
        b"shape": st.lists(st.integers(-2, 8), max_size=3),
    }
)
keys = st.sampled_from(
    [*[f"{C.IMAGE_PREFIX}{c}" for c in C.CAMERAS], C.STATE, C.TRAJECTORY_STATE, C.TASK, "prompt"]
)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    st.one_of(
        st.binary(max_size=64),
        values.map(lambda v: msgpack.packb(v, use_bin_type=True)),
        st.dictionaries(keys, values | arrayish, max_size=5).map(
            lambda v: msgpack.packb(v, use_bin_type=True)
        ),
    )
)
def test_fuzzed_frames_get_error_replies_and_the_server_keeps_serving(port, frame):
    with PolicyClient(f"127.0.0.1:{port}", timeout_s=10) as client:
        client._ws.send(frame)
        reply = client._ws.recv(timeout=10)
        assert isinstance(reply, str) and reply.startswith("error:")
        assert client.infer(make_obs())["action"].shape == (H, 7)


def test_four_concurrent_clients(port):
    results = []

    def worker():
        with PolicyClient(f"127.0.0.1:{port}") as c:
            for _ in range(5):
                results.append(c.infer(make_obs())["action"].shape)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert results == [(H, 7)] * 20 and time.monotonic() - t0 < 30


class BatchingPolicy:
    """Slow enough that concurrent requests queue up; echoes each request's state so mix-ups show."""

    def __init__(self):
        self.batch_sizes = []

    def batch(self, observations):
        self.batch_sizes.append(len(observations))
        time.sleep(0.05)
        return [known_policy(o) for o in observations]

    def __call__(self, obs):
        return self.batch([obs])[0]


def test_concurrent_requests_are_batched_and_answered_to_the_right_client():
    policy = BatchingPolicy()
    server = PolicyServer(policy, config=ServerConfig(host="127.0.0.1", port=0, max_batch=4))
    errors = []

    def worker(k):
        with PolicyClient(f"127.0.0.1:{p}") as c:
            for _ in range(4):
                obs = make_obs()
                obs[C.STATE] = np.full(8, k, np.float32)
                traj = c.infer(obs)["trajectory"]
                if not np.allclose(traj[0], [k + 0.005, k, k]):
                    errors.append((k, traj[0]))

    with BackgroundServer(server) as p:
        threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
    assert not errors and server.requests == 16
    assert max(policy.batch_sizes) > 1 and server.batches < 16


def test_run_cli_reports_an_unreachable_server(capsys):
    from traj2action.cli.main import main

    assert main(["run", "--server", "127.0.0.1:1", "--robot", "kinematic"]) == 2
    assert "cannot reach a policy server" in capsys.readouterr().err
    assert main(["run", "--server", "127.0.0.1:1", "--robot", "franka"]) == 2
    assert "needs a device config" in capsys.readouterr().err


def test_the_default_bind_is_loopback():
    assert ServerConfig().host == "127.0.0.1"


def test_a_token_is_required_when_set_and_stock_openpi_clients_can_send_it():
    import websockets

    cfg = ServerConfig(host="127.0.0.1", port=0, token="s3cret")
    with BackgroundServer(PolicyServer(known_policy, METADATA, config=cfg)) as p:
        for token in (None, "wrong"):
            with pytest.raises(ConnectionError, match="401"):
                PolicyClient(f"127.0.0.1:{p}", token=token)
        with PolicyClient(f"127.0.0.1:{p}", token="s3cret") as client:
            assert client.infer(make_obs())["action"].shape == (H, 7)
        stock = pytest.importorskip("openpi_client.websocket_client_policy")
        assert stock.WebsocketClientPolicy(host="127.0.0.1", port=p, api_key="s3cret").get_server_metadata()
        with pytest.raises(websockets.InvalidStatus):
            wsc.connect(f"ws://127.0.0.1:{p}", additional_headers={"Authorization": "Bearer nope"})


def test_connections_beyond_the_cap_are_refused_and_the_others_keep_working():
    cfg = ServerConfig(host="127.0.0.1", port=0, max_connections=2)
    with BackgroundServer(PolicyServer(known_policy, METADATA, config=cfg)) as p:
        with PolicyClient(f"127.0.0.1:{p}") as a, PolicyClient(f"127.0.0.1:{p}") as b:
            with pytest.raises(ConnectionError, match="503"):
                PolicyClient(f"127.0.0.1:{p}")
            assert a.infer(make_obs())["action"].shape == b.infer(make_obs())["action"].shape == (H, 7)
        time.sleep(0.2)  # both closed: room again
        with PolicyClient(f"127.0.0.1:{p}") as c:
            assert c.infer(make_obs())["action"].shape == (H, 7)


def test_non_finite_actions_are_an_error_reply_and_extreme_or_empty_inputs_are_refused(port):
    def nan_policy(obs):
        return {"action": np.full((H, 7), np.nan, np.float32)}

    server = PolicyServer(nan_policy, config=ServerConfig(host="127.0.0.1", port=0))
    with (
        BackgroundServer(server) as p,
        PolicyClient(f"127.0.0.1:{p}") as client,
        pytest.raises(ServerError, match="action is not finite"),
    ):
        client.infer(make_obs())
    with PolicyClient(f"127.0.0.1:{port}") as client:
        huge = make_obs()
        huge[C.STATE] = np.full(8, 1e38, np.float32)
        with pytest.raises(ServerError, match=r"observation\.state: \|value\| > 10000"):
            client.infer(huge)
        empty = make_obs()
        empty[f"{C.IMAGE_PREFIX}left"] = np.zeros((0, 16, 3), np.uint8)
        with pytest.raises(ServerError, match=r"images\.left: expected uint8 \(H, W, 3\) with H, W >= 1"):
            client.infer(empty)
        assert client.infer(make_obs())["action"].shape == (H, 7)
