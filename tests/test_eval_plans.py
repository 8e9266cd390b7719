"""``traj2action eval --plan own|noise|oracle``: what the action expert acts on in closed loop."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from traj2action import constants as C
from traj2action.cli.main import main
from traj2action.config import ConfigError, override
from traj2action.eval.evaluate import EvalConfig, evaluate_checkpoint
from traj2action.eval.plans import NoisePlanPolicy, OraclePlanPolicy
from traj2action.model import MODEL_PRESETS, build_policy, save_pretrained, unit_stats
from traj2action.model.policy import Traj2ActionPolicy
from traj2action.sim import make_env
from traj2action.train.checkpoint import save_checkpoint

ENV_DIM = make_env("pwb", render=False).environment_state_dim


def _policy(variant="traj2action"):
    cfg = override(MODEL_PRESETS["tiny"], [f"environment_state_dim={ENV_DIM}", "use_images=false"])
    cfg = override(cfg, [f"variant={variant}"])
    torch.manual_seed(0)
    return build_policy(cfg, unit_stats(cfg)).eval()


def _observation(policy, b=1):
    g = torch.Generator().manual_seed(1)
    return {
        C.STATE: torch.randn(b, policy.cfg.state_dim, generator=g),
        C.TRAJECTORY_STATE: torch.randn(b, 3, generator=g),
        C.ENVIRONMENT_STATE: torch.randn(b, ENV_DIM, generator=g),
        C.TASK: ["pick up the water bottle"] * b,
    }


def _noise(policy):
    g = torch.Generator().manual_seed(2)
    cfg = policy.cfg
    return {
        "action": torch.randn(1, cfg.chunk, cfg.max_action_dim, generator=g),
        "trajectory": torch.randn(1, cfg.chunk, cfg.max_trajectory_dim, generator=g),
    }


class ReadsPlan(Traj2ActionPolicy):
    """The tiny policy whose action velocity is its trajectory tokens' first dim (an untrained one's
    velocity is ~0 and reads nothing), so the actions show what plan reached the action expert."""

    def velocity(self, obs, x_act, x_traj, t, drop_prefix=None, has_action=None):
        return x_traj[..., :1].expand_as(x_act), torch.zeros_like(x_traj)


def test_the_action_expert_acts_on_the_oracle_plan_it_is_given():
    untrained = _policy()
    policy = ReadsPlan(untrained.cfg, untrained.stats).eval()
    h = policy.cfg.chunk
    line = np.linspace([0.4, 0.0, 0.3], [0.5, 0.1, 0.1], h).astype(np.float32)
    plans = iter([line, line, line[::-1].copy()])
    oracle = OraclePlanPolicy(policy, lambda: next(plans))
    obs, noise = _observation(policy), _noise(policy)
    first, again, other = (oracle.sample(obs, noise) for _ in range(3))
    np.testing.assert_allclose(first["trajectory"][0].numpy(), line)  # the reply shows the plan acted on
    torch.testing.assert_close(first["action"], again["action"])
    assert (first["action"] - other["action"]).abs().max() > 1e-4  # another plan, other actions
    free = ["plan_positions=true", "plan_step_limit_m=100"]  # the random start is metres from the plan
    follows = ReadsPlan(override(untrained.cfg, free), untrained.stats).eval()
    walked = OraclePlanPolicy(follows, lambda: line).sample(obs, noise)["action"][0, :, :3].cumsum(0)
    np.testing.assert_allclose((obs[C.TRAJECTORY_STATE] + walked).numpy(), line, atol=1e-5)  # executed
    noise_only = NoisePlanPolicy(policy).sample(obs, noise)
    assert "trajectory" not in noise_only and noise_only["action"].shape == first["action"].shape


def test_oracle_plans_refuse_batches_bad_plans_and_the_baseline():
    policy = _policy()
    h = policy.cfg.chunk
    with pytest.raises(ValueError, match="one observation at a time"):
        OraclePlanPolicy(policy, lambda: np.zeros((h, 3))).sample(_observation(policy, 2))
    bad = np.zeros((h, 3))
    bad[3, 1] = np.nan
    for plan in (np.zeros((h - 1, 3)), bad):
        with pytest.raises(ValueError, match="oracle plan must be finite"):
            OraclePlanPolicy(policy, lambda p=plan: p).sample(_observation(policy))
    with pytest.raises(ValueError, match="no trajectory expert"):
        OraclePlanPolicy(_policy("baseline"), lambda: bad)


def test_the_plan_noise_scale_scales_the_plans_initial_noise_and_nothing_else():
    policy = _policy()
    obs, noise = _observation(policy), _noise(policy)
    half = {"action": noise["action"], "trajectory": 0.5 * noise["trajectory"]}
    unscaled = policy.sample(obs, noise=half)
    policy.cfg = override(policy.cfg, ["trajectory_noise_scale=0.5"])
    scaled = policy.sample(obs, noise=noise)
    for key in ("action", "trajectory"):
        assert torch.equal(scaled[key], unscaled[key]), key
    policy.cfg = override(policy.cfg, ["trajectory_noise_scale=0"])
    zero = policy.sample(obs, noise=noise)
    assert torch.equal(
        zero["trajectory"],
        policy.sample(obs, noise={**noise, "trajectory": 0 * noise["trajectory"]})["trajectory"],
    )
    assert not torch.equal(zero["trajectory"], scaled["trajectory"])
    with pytest.raises(ConfigError, match="trajectory_noise_scale must be finite and >= 0"):
        override(policy.cfg, ["trajectory_noise_scale=-0.1"]).validate()


def _run(tmp_path, variant):
    """A run folder with one complete checkpoint of an untrained tiny ``variant``."""
    policy, run = _policy(variant), tmp_path / variant
    save_checkpoint(run, 1, lambda d: save_pretrained(policy, d), {"step": 1}, {"name": variant})
    return run


def test_eval_with_the_oracle_plan_records_it_and_refuses_what_it_cannot_do(tmp_path, capsys):
    ckpt = _run(tmp_path, "traj2action")
    cfg = EvalConfig(trials=1, max_steps=12, videos=0, plan="oracle")
    report = evaluate_checkpoint(ckpt, "pwb", tmp_path / "oracle", cfg, progress=False)
    saved = json.loads((tmp_path / "oracle" / "report.json").read_text())
    assert saved["config"]["plan"] == "oracle" and report["summary"]["trials"] == 1
    assert saved["config"]["plan_positions"] is False  # the checkpoint's own setting, as used
    args = ["eval", "--checkpoint", str(ckpt), "--task", "pwb", "--trials", "1", "--max-steps", "4"]
    assert (
        main([*args, "--plan-positions", "--videos", "0", "--out", str(tmp_path / "pp"), "--no-progress"])
        == 0
    )
    assert json.loads((tmp_path / "pp" / "report.json").read_text())["config"]["plan_positions"] is True
    assert saved["config"]["plan_noise_scale"] == 1.0  # the checkpoint's own setting, as used
    out = str(tmp_path / "ns")
    assert main([*args, "--plan-noise-scale", "0", "--videos", "0", "--out", out, "--no-progress"]) == 0
    assert json.loads((tmp_path / "ns" / "report.json").read_text())["config"]["plan_noise_scale"] == 0.0
    capsys.readouterr()
    with pytest.raises(ValueError, match="one-pick tasks"):
        evaluate_checkpoint(ckpt, "srp", tmp_path / "srp", cfg, progress=False)
    base = _run(tmp_path, "baseline")
    with pytest.raises(ValueError, match="--plan noise: variant 'baseline' has no trajectory expert"):
        evaluate_checkpoint(base, "pwb", tmp_path / "b", EvalConfig(trials=1, plan="noise"), progress=False)
    with pytest.raises(ValueError, match="unknown plan 'mine'"):
        evaluate_checkpoint(ckpt, "pwb", tmp_path / "m", EvalConfig(trials=1, plan="mine"), progress=False)
    assert not (tmp_path / "srp").exists() and not (tmp_path / "b").exists()
    with pytest.raises(SystemExit):
        main(["eval", "--checkpoint", str(ckpt), "--task", "pwb", "--plan", "mine"])
    assert "invalid choice: 'mine'" in capsys.readouterr().err


def test_eval_on_a_collections_layouts_starts_trial_k_as_its_episode_k(tmp_path):
    from traj2action.eval.evaluate import layout_reset_options
    from traj2action.sim import collect
    from traj2action.sim.collection import collection_layouts

    data = tmp_path / "data"
    collect("pwb", "robot", 2, data, seed=0, image_size=16, progress=False)
    cfg = EvalConfig(trials=2, max_steps=2, videos=0, layouts=str(data))
    _, seeds = collection_layouts(data)
    assert [layout_reset_options(cfg, "pwb")(k) for k in range(2)] == [{"seed": s} for s in seeds]
    report = evaluate_checkpoint(_run(tmp_path, "traj2action"), "pwb", tmp_path / "own", cfg, progress=False)
    assert report["config"]["layouts"] == str(data) and report["summary"]["trials"] == 2
    with pytest.raises(ValueError, match=r"has 2 episodes \(0..1\); trial 2 has none"):
        layout_reset_options(EvalConfig(trials=3, layouts=str(data)), "pwb")
    with pytest.raises(ValueError, match="holds pwb layouts, not ptt"):
        layout_reset_options(cfg, "ptt")
