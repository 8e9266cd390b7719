import numpy as np
import pytest

from traj2action import constants as C
from traj2action.robot import control_loop as L
from traj2action.robot.kinematic import KinematicRobot, KinematicRobotConfig
from traj2action.serve.client import PolicyClient, ServerError
from traj2action.serve.policy import InferenceConfig, load_policy_fn
from traj2action.serve.server import BackgroundServer, PolicyServer, ServerConfig


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import torch

    from traj2action.model import MODEL_PRESETS, build_policy, required_stats, save_pretrained

    cfg = MODEL_PRESETS["tiny"]
    stats = {k: {"mean": [0.0] * n, "std": [0.01] * n} for k, n in required_stats(cfg).items()}
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("ckpt")
    save_pretrained(build_policy(cfg, stats), out)
    return out, cfg


def obs_for(cfg, size=40):
    return {
        **{f"{C.IMAGE_PREFIX}{c}": np.full((size, size + 8, 3), 100, np.uint8) for c in cfg.cameras},
        C.STATE: np.array([0.5, 0, 0.3, 1, 0, 0, 0, 0.08], np.float32),
        C.TRAJECTORY_STATE: np.array([0.5, 0, 0.3], np.float32),
        C.ENVIRONMENT_STATE: np.zeros(cfg.environment_state_dim, np.float32),
        C.TASK: "pick up the water bottle",
    }


def test_checkpoint_policy_fn_is_deterministic_with_a_seed(checkpoint):
    path, cfg = checkpoint
    fn, meta, spec = load_policy_fn(path, InferenceConfig(seed=3))
    a, b = fn(obs_for(cfg)), fn(obs_for(cfg))
    assert a["action"].shape == (cfg.chunk, 7) and a["trajectory"].shape == (cfg.chunk, 3)
    np.testing.assert_array_equal(a["action"], b["action"])
    assert meta["action_horizon"] == cfg.chunk and meta["keys"]["reply"] == ["action", "trajectory"]
    assert spec.environment_state_dim == cfg.environment_state_dim
    other = {**obs_for(cfg), C.STATE: np.array([0.4, 0.1, 0.2, 1, 0, 0, 0, 0.0], np.float32)}
    rows = fn.batch([obs_for(cfg), other])
    np.testing.assert_allclose(rows[0]["action"], a["action"], atol=1e-5)
    np.testing.assert_allclose(rows[1]["action"], fn(other)["action"], atol=1e-5)


def test_served_checkpoint_drives_the_control_loop(checkpoint):
    path, cfg = checkpoint
    fn, meta, spec = load_policy_fn(path, InferenceConfig(seed=0))
    expected = fn(obs_for(cfg))["action"]
    server = PolicyServer(fn, meta, spec, ServerConfig(host="127.0.0.1", port=0))
    with BackgroundServer(server) as port, PolicyClient(f"127.0.0.1:{port}") as client:
        assert client.metadata == meta
        np.testing.assert_allclose(client.infer(obs_for(cfg))["action"], expected, rtol=1e-5, atol=1e-6)
        with pytest.raises(ServerError, match="environment_state"):
            client.infer({k: v for k, v in obs_for(cfg).items() if k != C.ENVIRONMENT_STATE})

        def remote(obs):
            return client.infer({**obs, C.ENVIRONMENT_STATE: np.zeros(cfg.environment_state_dim, np.float32)})

        robot = KinematicRobot(KinematicRobotConfig(image_size=32))
        rec = L.run_episode(robot, remote, execute_steps=4, max_steps=8, realtime=False, task="t")
    assert rec.stop_reason in (L.MAX_STEPS, L.UNSAFE_ACTION)
    assert len(rec.chunks) >= 1 and rec.chunks[0].action.shape == (cfg.chunk, 7)


def test_serve_cli_in_a_subprocess_with_the_stock_client(checkpoint, tmp_path):
    """`traj2action serve` on a run folder (latest checkpoint's pretrained/), reached by openpi's client."""
    import socket
    import subprocess
    import sys
    import time

    from traj2action.model import load_pretrained, save_pretrained
    from traj2action.train.checkpoint import save_checkpoint

    stock = pytest.importorskip("openpi_client.websocket_client_policy")
    path, cfg = checkpoint
    policy = load_pretrained(path)
    run = tmp_path / "run"
    save_checkpoint(run, 5, lambda d: save_pretrained(policy, d), {"step": 5}, {"name": "test"})
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "traj2action.cli.main", "serve", "--checkpoint", str(run), "--host", "127.0.0.1",
           "--port", str(port), "--seed", "1"]  # fmt: skip
    log = tmp_path / "serve.log"
    proc = subprocess.Popen(cmd, stderr=log.open("w"))
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                client = stock.WebsocketClientPolicy(host="127.0.0.1", port=port)
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.3)
        meta = client.get_server_metadata()
        assert meta["action_horizon"] == cfg.chunk
        assert meta["control_hz"] == cfg.control_hz  # `run` executes the chunk at the training rate
        out = client.infer(obs_for(cfg))
        assert out["action"].shape == (cfg.chunk, 7) and np.all(np.isfinite(out["action"]))
    finally:
        proc.terminate()
        proc.wait(10)


def test_serve_cli_names_a_folder_without_a_checkpoint(tmp_path):
    from traj2action.cli.main import main

    assert main(["serve", "--checkpoint", str(tmp_path), "--port", "0"]) == 2


def test_an_rtc_request_over_the_network_holds_the_committed_steps_and_a_plain_one_does_not(checkpoint):
    """The control loop's rtc keys travel as observation keys; the served model guides its chunk with
    them (committed steps within 5% of the previous chunk's range), and plain requests sample as before."""
    path, cfg = checkpoint
    fn, meta, spec = load_policy_fn(path, InferenceConfig(seed=0))
    server = PolicyServer(fn, meta, spec, ServerConfig(host="127.0.0.1", port=0))
    with BackgroundServer(server) as port, PolicyClient(f"127.0.0.1:{port}") as client:
        first = client.infer(obs_for(cfg))
        s, d = 3, 2
        prev = first["action"][s:]
        request = {
            **obs_for(cfg),
            C.RTC_ACTION_PREFIX: prev,
            C.RTC_TRAJECTORY_PREFIX: first["trajectory"][s:],
            C.RTC_DELAY: d,
        }
        guided = client.infer(request)["action"]
        plain = client.infer(obs_for(cfg))["action"]
        span = float(prev.max() - prev.min())
        assert np.abs(guided[:d] - prev[:d]).max() < 0.05 * span
        np.testing.assert_allclose(plain, first["action"], rtol=1e-5, atol=1e-6)  # same seed, no prefix
        with pytest.raises(ServerError, match=r"rtc\.action_prefix must be finite"):
            client.infer({**request, C.RTC_DELAY: 99})
        robot = KinematicRobot(KinematicRobotConfig(image_size=32))

        def remote(obs):
            return client.infer({**obs, C.ENVIRONMENT_STATE: np.zeros(cfg.environment_state_dim, np.float32)})

        rec = L.run_episode(
            robot,
            remote,
            execute_steps=3,
            max_steps=9,
            realtime=False,
            mode="rtc",
            inference_delay_steps=1,
            task="t",
        )
    assert len(rec.chunks) >= 2 and rec.stop_reason in (L.MAX_STEPS, L.UNSAFE_ACTION)
