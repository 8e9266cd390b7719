"""The attention mask of docs/model.md: the table block by block, the random-mask rows, padding, and
the same facts proven through the network (outputs and gradients)."""

from __future__ import annotations

import pytest
import torch

from traj2action import constants as C
from traj2action.config import ConfigError, override
from traj2action.model import MODEL_PRESETS, build_policy, synthetic_batch, unit_stats
from traj2action.model.masks import S_TRAJ, A, P, S, T, attention_mask, block_table, positions

# Row attends column, P S' T S A — written out independently of the implementation.
DESIGN_TABLE = {
    "P": "P",
    "S'": "P S'",
    "T": "P S' T",
    "S": "P T S",
    "A": "P T S A",
}
NAMES = {P: "P", S_TRAJ: "S'", T: "T", S: "S", A: "A"}
LAYOUT = torch.tensor([P, P, P, S_TRAJ, T, T, S, A, A])


def _expected(row: int, col: int) -> bool:
    return NAMES[col] in DESIGN_TABLE[NAMES[row]].split()


def test_block_table_is_the_design_table():
    mask = attention_mask(LAYOUT, torch.ones(1, len(LAYOUT), dtype=torch.bool), block_table())[0]
    for i, r in enumerate(LAYOUT.tolist()):
        for j, c in enumerate(LAYOUT.tolist()):
            assert bool(mask[i, j]) == (_expected(r, c) or i == j), (NAMES[r], NAMES[c])


def test_public_implementation_option_lets_robot_state_see_trajectory_state():
    table = block_table(robot_state_attends_trajectory_state=True)
    assert table[S, S_TRAJ] and not block_table()[S, S_TRAJ]
    assert (table ^ block_table()).sum() == 1  # nothing else changes
    assert not table[A, S_TRAJ]
    both = block_table(True, action_attends_trajectory_state=True)
    assert both[A, S_TRAJ] and both[S, S_TRAJ] and (both ^ block_table()).sum() == 2


def test_blind_action_option_cuts_only_the_plan_from_the_action_side():
    table = block_table(action_attends_trajectory=False)
    assert not table[S, T] and not table[A, T]
    assert (table ^ block_table()).sum() == 2  # T still sees P and S'; S and A still see P, S, A


@pytest.mark.parametrize("kernel", ["stacked", "reference"])
def test_a_blind_action_expert_samples_the_same_actions_whatever_the_plan(kernel):
    """The control of docs/results.md: with action_attends_trajectory off, the action chunk does not move
    when the trajectory's noise (hence the plan) does, through both cached denoising kernels, while the
    plan does move; with the option on, the actions move with it."""
    same_actions = {}
    for blind in (True, False):
        policy, cfg = _policy(action_attends_trajectory=not blind, denoise_kernel=kernel)
        obs = synthetic_batch(cfg, 2)
        g = torch.Generator().manual_seed(1)
        act = torch.randn(2, cfg.chunk, cfg.max_action_dim, generator=g)
        plans = [torch.randn(2, cfg.chunk, cfg.max_trajectory_dim, generator=g) for _ in range(2)]
        with torch.no_grad():
            out = [policy.sample(obs, noise={"action": act, "trajectory": p}) for p in plans]
        assert not torch.allclose(out[0]["trajectory"], out[1]["trajectory"], atol=1e-3)
        same_actions[blind] = torch.allclose(out[0]["action"], out[1]["action"], atol=1e-6)
    assert same_actions == {True: True, False: False}


def test_action_side_cuts_need_a_trajectory_expert_and_leave_the_actions_an_input():
    with pytest.raises(ConfigError, match="action_attends_trajectory"):
        _policy("baseline", action_attends_trajectory=False)
    with pytest.raises(ConfigError, match="action_attends_prefix"):
        _policy("baseline", action_attends_prefix=False)
    with pytest.raises(ConfigError, match="both be false"):
        _policy(action_attends_trajectory=False, action_attends_prefix=False)
    with pytest.raises(ConfigError, match="action_attends_prefix=false"):
        _policy(traj_to_action_mask_prob=1.0)
    _policy(traj_to_action_mask_prob=1.0, action_attends_prefix=False)


def test_prefix_blind_option_cuts_the_prefix_from_the_action_side_at_sampling_too():
    """Unlike the training-time prefix drop, the cut holds in eval: on one layer (where T carries no P
    yet) the action velocity does not move with the images, while the plan's does."""
    table = block_table(action_attends_prefix=False)
    assert not table[S, P] and not table[A, P] and (table ^ block_table()).sum() == 2
    policy, cfg = _policy(action_attends_prefix=False, **ONE_LAYER)
    obs = synthetic_batch(cfg, 2)
    x_act, x_traj, t = _noisy(cfg, 2)
    key = C.IMAGE_PREFIX + cfg.cameras[0]
    moved = dict(obs, **{key: obs[key].flip(0)})
    with torch.no_grad():
        (v_act, v_traj), (v_act2, v_traj2) = (policy.velocity(o, x_act, x_traj, t) for o in (obs, moved))
    assert torch.allclose(v_act2, v_act, atol=1e-6)
    assert not torch.allclose(v_traj2, v_traj, atol=1e-3)
    # The cached denoising kernels (what sampling runs) keep the cut: they agree with the uncached forward.
    noise = {"action": x_act, "trajectory": x_traj}
    with torch.no_grad():
        uncached = policy.sample(obs, noise=noise, use_cache=False)
        for kernel in ("stacked", "reference"):
            cached = _policy(action_attends_prefix=False, denoise_kernel=kernel, **ONE_LAYER)[0].sample(
                obs, noise=noise
            )
            for k in uncached:
                assert torch.allclose(cached[k], uncached[k], atol=1e-5), (kernel, k)


def test_random_mask_removes_prefix_from_action_rows_of_chosen_samples_only():
    valid = torch.ones(2, len(LAYOUT), dtype=torch.bool)
    full = attention_mask(LAYOUT, valid, block_table())
    cut = attention_mask(LAYOUT, valid, block_table(), drop_prefix=torch.tensor([True, False]))
    assert torch.equal(cut[1], full[1])
    rows_sa = (LAYOUT == S) | (LAYOUT == A)
    cols_p = LAYOUT == P
    assert not cut[0][rows_sa][:, cols_p].any()
    assert full[0][rows_sa][:, cols_p].all()
    keep = ~(rows_sa[:, None] & cols_p[None, :])
    assert torch.equal(cut[0][keep], full[0][keep])  # T rows keep P; S/A keep T, S, A


def test_padding_columns_are_masked_for_every_row():
    valid = torch.ones(1, len(LAYOUT), dtype=torch.bool)
    valid[0, 1] = False  # a padded prefix token
    mask = attention_mask(LAYOUT, valid, block_table())[0]
    assert mask[:, 1].sum() == 1 and mask[1, 1]  # only its own (ignored) row keeps the diagonal
    assert torch.equal(positions(valid)[0, :4], torch.tensor([0, 0, 1, 2]))


def _policy(variant="traj2action", **kw):
    cfg = override(MODEL_PRESETS["tiny"], [f"variant={variant}", *[f"{k}={v}" for k, v in kw.items()]])
    torch.manual_seed(0)
    return build_policy(cfg, unit_stats(cfg)).eval(), cfg


def _noisy(cfg, b, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, cfg.chunk, cfg.max_action_dim, generator=g),
        torch.randn(b, cfg.chunk, cfg.max_trajectory_dim, generator=g),
        torch.rand(b, generator=g),
    )


ONE_LAYER = {"vlm.depth": 1, "expert.depth": 1}


@pytest.mark.parametrize("variant", ["traj2action", "shared_expert"])
def test_trajectory_state_never_reaches_actions_and_actions_never_reach_trajectory(variant):
    """No attention edge runs S' -> S/A. Across layers S' still reaches A through T (A follows the plan,
    which is conditioned on q'_t), so the S' claim is checked on one layer, where T carries no S' yet."""
    policy, cfg = _policy(variant, **ONE_LAYER)
    obs = synthetic_batch(cfg, 2)
    x_act, x_traj, t = _noisy(cfg, 2)
    v_act, v_traj = policy.velocity(obs, x_act, x_traj, t)

    moved = dict(obs, **{C.TRAJECTORY_STATE: obs[C.TRAJECTORY_STATE] + 3.0})
    v_act2, v_traj2 = policy.velocity(moved, x_act, x_traj, t)
    assert torch.allclose(v_act2, v_act, atol=1e-6)
    assert not torch.allclose(v_traj2, v_traj, atol=1e-3)

    moved = dict(obs, **{C.STATE: obs[C.STATE] + 3.0})
    v_act3, v_traj3 = policy.velocity(moved, x_act + 1.0, x_traj, t)
    assert torch.allclose(v_traj3, v_traj, atol=1e-6)
    assert not torch.allclose(v_act3, v_act, atol=1e-3)


def test_gradients_follow_the_mask():
    policy, cfg = _policy(**ONE_LAYER)
    obs = synthetic_batch(cfg, 2)
    obs[C.TRAJECTORY_STATE].requires_grad_(True)
    obs[C.STATE].requires_grad_(True)
    img = obs[C.IMAGE_PREFIX + cfg.cameras[0]].requires_grad_(True)
    x_act, x_traj, t = _noisy(cfg, 2)
    x_act.requires_grad_(True)
    x_traj.requires_grad_(True)
    v_act, v_traj = policy.velocity(obs, x_act, x_traj, t)

    g = torch.autograd.grad(
        v_act.sum(), [obs[C.TRAJECTORY_STATE], x_traj, img], allow_unused=True, retain_graph=True
    )
    assert g[0] is None or not g[0].any()  # S' is invisible to S and A
    assert g[1].abs().sum() > 0 and g[2].abs().sum() > 0  # T and P are visible
    g = torch.autograd.grad(v_traj.sum(), [obs[C.STATE], x_act], allow_unused=True)
    assert all(x is None or not x.any() for x in g)  # S and A are invisible to S' and T

    v_act, _ = policy.velocity(obs, x_act, x_traj, t, drop_prefix=torch.tensor([True, False]))
    (g_img,) = torch.autograd.grad(v_act[0].sum(), [img], retain_graph=True)
    assert not g_img[0].any()  # the masked sample's action rows do not see its images
    (g_img,) = torch.autograd.grad(v_act[1].sum(), [img])
    assert g_img[1].abs().sum() > 0


def test_random_mask_is_per_sample_in_training_only_and_per_batch_by_option():
    policy, _ = _policy()
    policy.train()
    torch.manual_seed(0)
    draws = torch.stack([policy._drop_prefix(64, torch.device("cpu")) for _ in range(40)])  # (40, 64)
    assert 0.15 < draws.float().mean() < 0.25
    assert (draws.any(1) & ~draws.all(1)).any()  # samples of one batch differ
    policy.eval()
    assert policy._drop_prefix(64, torch.device("cpu")) is None

    per_batch, _ = _policy(mask_per_batch=True)
    per_batch.train()
    draws = torch.stack([per_batch._drop_prefix(16, torch.device("cpu")) for _ in range(60)])
    assert torch.equal(draws.all(1), draws.any(1)) and draws.any()

    baseline, _ = _policy("baseline")
    baseline.train()
    assert baseline._drop_prefix(16, torch.device("cpu")) is None  # no trajectory to act from


def test_baseline_is_pi0_layout_without_trajectory_tokens():
    policy, cfg = _policy("baseline")
    _, prefix_valid = policy.embed_prefix(synthetic_batch(cfg, 1))
    blocks, _ = policy._layout(prefix_valid)
    suffix = blocks[prefix_valid.shape[1] :].tolist()
    assert suffix == [S] + [A] * cfg.chunk  # pi0: one state token, H action tokens
    assert not any("trajectory" in name for name in policy.state_dict())
