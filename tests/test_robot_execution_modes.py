"""The control loop's execution modes (sync, async, rtc, temporal-ensemble) with simulated and real inference delay, and
real-time chunking's guided sampling (model.rtc)."""

import threading
import time

import numpy as np
import pytest
import torch

from traj2action import constants as C
from traj2action.config import override
from traj2action.model import MODEL_PRESETS, build_policy, synthetic_batch, unit_stats
from traj2action.model.rtc import ChunkPrefix, guidance_weight, prefix_weights
from traj2action.robot import control_loop as L
from traj2action.robot.kinematic import KinematicRobot

H = 12


def numbered_policy(seen=None):
    """Chunk n's action i moves +x by (n + 1) mm and carries i in its rotation slot, so the sent actions
    tell which chunk and step they came from; the trajectory echoes them."""

    def fn(obs):
        n = len(seen) if seen is not None else 0
        if seen is not None:
            seen.append(dict(obs))
        a = np.zeros((H, 7))
        a[:, 0] = 0.001 * (n + 1)
        a[:, 5] = 0.001 * np.arange(H)  # step index, in a small yaw
        a[:, 6] = -1.0
        return {"action": a, "trajectory": np.cumsum(a[:, :3], axis=0)}

    return fn


def test_sync_holds_still_for_the_simulated_delay_at_every_chunk():
    rec = L.run_episode(
        KinematicRobot(),
        numbered_policy(),
        execute_steps=4,
        max_steps=18,
        realtime=False,
        inference_delay_steps=2,
    )
    holds = [s["hold"] for s in rec.steps]
    assert holds == [True, True, False, False, False, False] * 3
    assert rec.summary()["hold_steps"] == 6


@pytest.mark.parametrize("mode", ["async", "rtc"])
def test_async_and_rtc_never_idle_after_the_first_chunk_and_switch_where_the_new_chunk_arrives(mode):
    seen = []
    d, s = 3, 5
    rec = L.run_episode(
        KinematicRobot(),
        numbered_policy(seen),
        execute_steps=s,
        max_steps=3 + 3 * s,
        realtime=False,
        mode=mode,
        inference_delay_steps=d,
    )
    holds = [st["hold"] for st in rec.steps]
    assert holds == [True] * d + [False] * 3 * s  # only the very first inference waits
    # Which chunk and step each sent action came from. The robot waited for chunk 0, so it runs from its
    # step 0: steps 0..4, then 5..7 while chunk 1 is computed; chunk 1 arrives after d steps and starts at
    # its step d (3..4, then 5..7 during the next inference), and so on: s actions per chunk after the first.
    chunk = [round(a[0] * 1000) - 1 for a in rec.sent[d:]]
    step = [round(a[5] * 1000) for a in rec.sent[d:]]
    assert chunk == [0] * 8 + [1] * 5 + [2] * 2
    assert step == [*range(8), *range(3, 8), 3, 4]
    if mode == "rtc":  # the request carries the running chunk over one execution horizon
        assert C.RTC_ACTION_PREFIX not in seen[0]
        prefix = seen[1][C.RTC_ACTION_PREFIX]
        assert prefix.shape == (s, 7) and seen[1][C.RTC_DELAY] == d
        np.testing.assert_allclose(prefix[:, 5], 0.001 * np.arange(s, 2 * s))
        assert seen[1][C.RTC_TRAJECTORY_PREFIX].shape == (s, 3)
    else:
        assert all(C.RTC_ACTION_PREFIX not in o for o in seen)


@pytest.mark.parametrize("mode", ["async", "temporal-ensemble"])
def test_realtime_async_sends_one_command_per_period_while_the_policy_thinks(mode):
    """Inference (20 ms) well shorter than what the chunk has left (8 steps of 20 ms): no hold after the
    first chunk, and the commands keep the control period. (With 60 ms of inference, 2.7x headroom, a
    loaded 2-core machine let a hold through once; 8x keeps the claim and not the scheduler's noise.)"""
    calls = []

    def slow(obs):
        calls.append(time.monotonic())
        time.sleep(0.02)
        return numbered_policy()(obs)

    rec = L.run_episode(KinematicRobot(), slow, control_hz=50, execute_steps=4, max_steps=40, mode=mode)
    holds = [s["hold"] for s in rec.steps]
    first = holds.index(False)
    assert not any(holds[first:]) and len(calls) >= 4
    sent_times = [s["t"] for s in rec.steps] if "t" in rec.steps[0] else None
    assert sent_times is None or np.all(np.diff(sent_times) > 0)
    assert rec.duration_s >= 39 / 50 * 0.95


def test_a_stop_or_a_policy_error_during_async_inference_ends_cleanly():
    stop = threading.Event()
    release = threading.Event()

    def fn(obs):
        if fn.calls:
            stop.set()  # stopped while the second inference runs
            release.wait(2)
        fn.calls += 1
        return numbered_policy()(obs)

    fn.calls = 0
    rec = L.run_episode(
        KinematicRobot(), fn, control_hz=100, execute_steps=3, max_steps=100, mode="async", stop=stop
    )
    release.set()
    n = len(rec.sent)
    assert rec.stop_reason == L.STOPPED and n < 100
    time.sleep(0.1)
    assert len(rec.sent) == n  # nothing sent after the stop

    def failing(obs):
        if failing.calls:
            raise RuntimeError("model exploded")
        failing.calls += 1
        return numbered_policy()(obs)

    for mode in ("rtc", "temporal-ensemble"):
        failing.calls = 0
        rec = L.run_episode(
            KinematicRobot(), failing, control_hz=100, execute_steps=3, max_steps=100, mode=mode
        )
        assert rec.stop_reason == L.POLICY_ERROR and "model exploded" in rec.error


def test_temporal_ensemble_averages_every_chunk_that_covers_a_step():
    """Delay 2: chunk n is requested at step 2n and predicts from there; step t's command is the mean of
    chunks 0..t//2 (those started by t) weighted exp(-decay * i), oldest first; no hold after the first."""
    decay, d = 0.5, 2
    rec = L.run_episode(
        KinematicRobot(),
        numbered_policy([]),
        max_steps=10,
        realtime=False,
        mode="temporal-ensemble",
        inference_delay_steps=d,
        ensemble_decay=decay,
    )
    holds = [st["hold"] for st in rec.steps]
    assert holds == [True] * d + [False] * 8
    assert [c.step for c in rec.chunks] == [0, 2, 4, 6, 8]
    for t in range(d, 10):
        n = np.arange(t // d)  # chunks 0 .. t//d - 1 have arrived by step t
        w = np.exp(-decay * n)
        x = 0.001 * (n + 1)  # chunk n's +x
        yaw = 0.001 * (t - d * n)  # chunk n's step index at t
        np.testing.assert_allclose(rec.sent[t, 0], (w * x).sum() / w.sum(), atol=1e-12)
        np.testing.assert_allclose(rec.sent[t, 5], (w * yaw).sum() / w.sum(), atol=1e-12)
        assert rec.steps[t]["chunk"] == n[-1]
    a, newest = L.ensemble_action(rec.chunks, 1000, decay)
    assert a is None and newest is None  # no chunk reaches that far


def test_temporal_ensemble_without_delay_asks_for_a_chunk_every_step():
    rec = L.run_episode(
        KinematicRobot(), numbered_policy(), max_steps=6, realtime=False, mode="temporal-ensemble"
    )
    assert [c.step for c in rec.chunks] == list(range(6)) and not any(s["hold"] for s in rec.steps)
    np.testing.assert_allclose(rec.sent[0, 0], 0.001)  # step 0: chunk 0 alone


def test_bad_modes_are_refused():
    with pytest.raises(ValueError, match="mode"):
        L.run_episode(KinematicRobot(), numbered_policy(), mode="fast", realtime=False)
    with pytest.raises(ValueError, match="ensemble_decay"):
        L.run_episode(KinematicRobot(), numbered_policy(), ensemble_decay=float("nan"), realtime=False)


# ---------------------------------------------------------------------------------------------- guidance
def test_the_guidance_weight_schedule_is_the_documented_one():
    w = prefix_weights(horizon=8, overlap=6, delay=2)
    c = (6 - np.arange(2, 6)) / (6 - 2 + 1)
    np.testing.assert_allclose(w[:2], 1.0)
    np.testing.assert_allclose(w[2:6], c * (np.exp(c) - 1) / (np.e - 1), rtol=1e-6)
    np.testing.assert_allclose(w[6:], 0.0)
    assert torch.all(w[2:6].diff() < 0)
    t = torch.tensor([1.0, 0.5, 0.1])  # tau = 0, 0.5, 0.9
    np.testing.assert_allclose(
        guidance_weight(t, 5.0), [5.0, 2.0, min(5.0, 0.1 / (0.9 * (0.01 / 0.82)))], rtol=1e-5
    )
    with pytest.raises(ValueError, match="delay"):
        prefix_weights(8, 3, 4)


def _tiny(variant="traj2action"):
    cfg = override(MODEL_PRESETS["tiny"], [f"variant={variant}"])
    torch.manual_seed(0)
    return build_policy(cfg, unit_stats(cfg)).eval(), cfg


def _noise(cfg, seed):
    g = torch.Generator().manual_seed(seed)
    return {
        "action": torch.randn(2, cfg.chunk, cfg.max_action_dim, generator=g),
        "trajectory": torch.randn(2, cfg.chunk, cfg.max_trajectory_dim, generator=g),
    }


def test_rtc_with_nothing_committed_equals_plain_sampling():
    policy, cfg = _tiny()
    obs = synthetic_batch(cfg, 2)
    with torch.no_grad():
        plain = policy.sample(obs, noise=_noise(cfg, 1))
        empty = policy.sample(obs, noise=_noise(cfg, 1), prefix=ChunkPrefix(action=torch.zeros(2, 0, 7)))
    for key in plain:
        assert torch.equal(plain[key], empty[key])


@pytest.mark.parametrize("variant", ["traj2action", "baseline"])
def test_rtc_holds_the_committed_steps_of_both_chunks_to_the_previous_chunk(variant):
    """Tolerance: 5% of the previous chunk's range (measured 0.6-2.8% on this untrained tiny model), where
    unguided sampling from the same noise misses by more than the range itself."""
    policy, cfg = _tiny(variant)
    obs = synthetic_batch(cfg, 2)
    s, d = 3, 2
    with torch.no_grad():
        old = policy.sample(obs, noise=_noise(cfg, 0))
        free = policy.sample(obs, noise=_noise(cfg, 1))
        prev_a = old["action"][:, s:]
        prev_t = old["trajectory"][:, s:] if "trajectory" in old else None
        new = policy.sample(obs, noise=_noise(cfg, 1), prefix=ChunkPrefix(prev_a, prev_t, delay=d))
    span = float(prev_a.max() - prev_a.min())
    assert (new["action"][:, :d] - prev_a[:, :d]).abs().max() < 0.05 * span
    assert (free["action"][:, :d] - prev_a[:, :d]).abs().max() > 0.5 * span
    if prev_t is not None:
        tspan = float(prev_t.max() - prev_t.min())
        assert (new["trajectory"][:, :d] - prev_t[:, :d]).abs().max() < 0.05 * tspan
    # beyond the overlap nothing is guided: the tail is free
    assert new["action"].shape == old["action"].shape


def test_bad_prefixes_are_refused():
    from traj2action.model import InputError

    policy, cfg = _tiny()
    obs = synthetic_batch(cfg, 2)
    with pytest.raises(InputError, match="prefix action"):
        policy.sample(obs, prefix=ChunkPrefix(action=torch.zeros(2, cfg.chunk + 1, 7)))
    with pytest.raises(InputError, match="prefix trajectory"):
        policy.sample(obs, prefix=ChunkPrefix(torch.zeros(2, 3, 7), torch.zeros(2, 2, 3), delay=1))


def test_seams_and_idle_steps_are_measured():
    sync = L.run_episode(
        KinematicRobot(),
        numbered_policy([]),
        execute_steps=4,
        max_steps=18,
        realtime=False,
        inference_delay_steps=2,
    )
    summary = sync.summary()
    assert summary["hold_steps_after_start"] == 4  # two boundaries after the first chunk, 2 steps each
    assert summary["seam_jump_m"] == pytest.approx(0.003, abs=1e-9)  # from holding still to chunk 2's 3 mm
    assert summary["within_chunk_jump_m"] == pytest.approx(0.0, abs=1e-9)
    rtc = L.run_episode(
        KinematicRobot(), numbered_policy([]), execute_steps=4, max_steps=18, realtime=False, mode="rtc",
        inference_delay_steps=2,
    )  # fmt: skip
    assert rtc.summary()["hold_steps_after_start"] == 0
    assert rtc.summary()["seam_jump_m"] == pytest.approx(0.001, abs=1e-9)  # chunk n moves (n + 1) mm a step
