"""Policy-server overhead: loopback round trip minus inference, and throughput with concurrent clients.

The server is ``traj2action serve`` in its own process, on a checkpoint of ``--preset`` with random
weights (only speed is measured); clients send simulation-sized observations over 127.0.0.1.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time


def add_arguments(p) -> None:
    p.add_argument("--preset", default="small", help="model preset (default: the small simulation preset)")
    p.add_argument("--requests", type=int, default=20, help="sequential requests for the latency figures")
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--per-client", type=int, default=10, help="requests per concurrent client")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast inference")
    p.add_argument("--threads", type=int, default=0, help="torch threads, in-process and server (0: default)")


def _policy(preset: str):
    import torch

    from traj2action.model import MODEL_PRESETS, build_policy, required_stats

    cfg = MODEL_PRESETS[preset]
    stats = {k: {"mean": [0.0] * n, "std": [1.0] * n} for k, n in required_stats(cfg).items()}
    torch.manual_seed(0)
    return build_policy(cfg, stats)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _connect(url: str, proc: subprocess.Popen, timeout_s: float = 300):
    from traj2action.serve.client import PolicyClient

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return PolicyClient(url, open_timeout_s=5)
        except ConnectionError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _observation(cfg):
    import numpy as np

    from traj2action import constants as C

    rng = np.random.default_rng(0)
    s = cfg.vision.image_size
    obs = {f"{C.IMAGE_PREFIX}{c}": rng.integers(0, 255, (s, s, 3), dtype=np.uint8) for c in cfg.cameras}
    obs[C.STATE] = np.array([0.5, 0, 0.3, 1, 0, 0, 0, 0.08], np.float32)
    obs[C.TRAJECTORY_STATE] = obs[C.STATE][:3].copy()
    if cfg.environment_state_dim:
        obs[C.ENVIRONMENT_STATE] = np.zeros(cfg.environment_state_dim, np.float32)
    obs[C.TASK] = "pick up the water bottle"
    return obs


def _protocol_only(obs, chunk: int, n: int) -> list[float]:
    """Round trips to an in-process server whose policy returns a fixed chunk: the pure protocol cost
    (encode, validate, thread hand-offs, decode) for this observation size."""
    import numpy as np

    from traj2action.serve.client import PolicyClient
    from traj2action.serve.server import BackgroundServer, PolicyServer, ServerConfig

    reply = {"action": np.zeros((chunk, 7), np.float32), "trajectory": np.zeros((chunk, 3), np.float32)}
    server = PolicyServer(lambda o: dict(reply), config=ServerConfig(host="127.0.0.1", port=0))
    out = []
    with BackgroundServer(server) as port, PolicyClient(f"127.0.0.1:{port}") as client:
        for _ in range(n + 3):
            t0 = time.perf_counter()
            client.infer(obs)
            out.append(time.perf_counter() - t0)
    return out[3:]


def _median_ms(xs) -> float:
    return round(statistics.median(xs) * 1e3, 3)


def run(args) -> dict:
    import torch

    from traj2action.model import save_pretrained
    from traj2action.serve.client import PolicyClient
    from traj2action.serve.policy import InferenceConfig, ModelPolicy

    if args.threads:
        torch.set_num_threads(args.threads)
    policy = _policy(args.preset)
    cfg = policy.cfg
    fn = ModelPolicy(policy, InferenceConfig(autocast="bf16" if args.bf16 else "none", seed=0))
    obs = _observation(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        save_pretrained(policy, tmp)
        port = _free_port()
        cmd = [sys.executable, "-m", "traj2action.cli.main", "serve", "--checkpoint", tmp, "--host", "127.0.0.1",
               "--port", str(port), "--seed", "0", *(["--bf16"] if args.bf16 else [])]  # fmt: skip
        env = dict(os.environ, **({"OMP_NUM_THREADS": str(args.threads)} if args.threads else {}))
        proc = subprocess.Popen(cmd, env=env, stderr=subprocess.DEVNULL)
        url = f"127.0.0.1:{port}"
        try:
            rtt, overhead, server_infer, inproc = [], [], [], []
            with _connect(url, proc) as client:
                for _ in range(3):
                    client.infer(obs)
                    fn(obs)
                for _ in range(args.requests):  # alternate, so both see the same load on a shared machine
                    t0 = time.perf_counter()
                    fn(obs)
                    inproc.append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    out = client.infer(obs)
                    dt = time.perf_counter() - t0
                    infer = out["server_timing"]["infer_ms"] / 1e3
                    rtt.append(dt)
                    server_infer.append(infer)
                    overhead.append(dt - infer)
            print(f"[bench serve] sequential: median round trip {_median_ms(rtt)} ms", file=sys.stderr)

            done: list[float] = []

            def worker() -> None:
                with PolicyClient(url) as c:
                    for _ in range(args.per_client):
                        t0 = time.perf_counter()
                        c.infer(obs)
                        done.append(time.perf_counter() - t0)

            threads = [threading.Thread(target=worker) for _ in range(args.clients)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall = time.perf_counter() - t0
        finally:
            proc.terminate()
            proc.wait(10)
    protocol = _protocol_only(obs, cfg.chunk, args.requests)
    return {
        "preset": args.preset,
        "bf16": bool(args.bf16),
        "image_size": cfg.vision.image_size,
        "cameras": list(cfg.cameras),
        "requests": args.requests,
        "inprocess_inference_ms_median": _median_ms(inproc),
        "server_inference_ms_median": _median_ms(server_infer),
        "roundtrip_ms_median": _median_ms(rtt),
        "overhead_ms_median": _median_ms(overhead),
        "overhead_ms_p90": round(sorted(overhead)[int(0.9 * (len(overhead) - 1))] * 1e3, 3),
        "roundtrip_minus_inprocess_ms": round(_median_ms(rtt) - _median_ms(inproc), 3),
        "target_overhead_ms": 5.0,
        "concurrent_clients": args.clients,
        "concurrent_requests": len(done),
        "concurrent_requests_per_s": round(len(done) / wall, 2),
        "concurrent_latency_ms_median": _median_ms(done),
        "protocol_only_roundtrip_ms_median": _median_ms(protocol),
        "note": "overhead = round trip minus the server's own inference time per request; shared 2-core CPU",
    }
