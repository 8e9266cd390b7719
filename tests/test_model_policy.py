"""The policy: variants, loss masks, sampling (cache, determinism, dtype), checkpoints and bad input."""

from __future__ import annotations

import json

import pytest
import torch

from traj2action import constants as C
from traj2action.config import ConfigError, override
from traj2action.model import (
    MODEL_PRESETS,
    VARIANTS,
    CheckpointError,
    InputError,
    backbone,
    build_policy,
    load_pretrained,
    save_pretrained,
    synthetic_batch,
    unit_stats,
)
from traj2action.model.policy import ACTION_ROWS, PLAN_ROWS

TINY = MODEL_PRESETS["tiny"]


def _cfg(variant="traj2action", *extra):
    return override(TINY, [f"variant={variant}", *extra])


def _policy(variant="traj2action", *extra, seed=0):
    cfg = _cfg(variant, *extra)
    torch.manual_seed(seed)
    return build_policy(cfg, unit_stats(cfg)), cfg


def _noise(cfg, b, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "action": torch.randn(b, cfg.chunk, cfg.max_action_dim, generator=g),
        "trajectory": torch.randn(b, cfg.chunk, cfg.max_trajectory_dim, generator=g),
    }


def _loss(policy, batch, seed=0):
    torch.manual_seed(seed)
    return policy.compute_loss(batch)


def test_every_preset_validates_and_the_variants_build_what_they_need():
    for name in ("small", "small-state", "tiny"):
        assert MODEL_PRESETS[name].validate() is MODEL_PRESETS[name]
    override(MODEL_PRESETS["pi0"], ["tokenizer_path=/some/dir"]).validate()
    names = {}
    for v in VARIANTS:
        policy, _ = _policy(v)
        names[v] = set(policy.state_dict())
    assert not any("trajectory" in k for k in names["baseline"] | names["naive_cotrain"])
    assert any(k.startswith("trajectory_expert.") for k in names["traj2action"])
    shared = names["shared_expert"]
    assert not any(k.startswith("trajectory_expert.") for k in shared)
    assert any(k.startswith("trajectory_head.") for k in shared)  # own in/out projections, shared stack
    with pytest.raises(ConfigError, match="variant"):
        override(TINY, ["variant=pi05"])


def test_pi0_preset_has_the_pi0_shapes():
    cfg = MODEL_PRESETS["pi0"]
    assert (cfg.vision.image_size, cfg.vision.patch_size, cfg.vision.width, cfg.vision.depth) == (
        224,
        14,
        1152,
        27,
    )
    assert (cfg.vlm.width, cfg.vlm.depth, cfg.vlm.mlp_dim, cfg.vlm.num_kv_heads) == (2048, 18, 16384, 1)
    assert (cfg.expert.width, cfg.expert.depth, cfg.expert.mlp_dim, cfg.expert.head_dim) == (
        1024,
        18,
        4096,
        256,
    )
    assert cfg.vocab_size == 257152 and cfg.max_action_dim == 32 and cfg.chunk == 50
    with pytest.raises(ConfigError, match="tokenizer_path"):
        cfg.validate()


def _capture_velocity_grads(policy):
    """Keep each head's predicted velocity (B, H, D) and, after backward, its gradient."""
    seen = {}

    def hook(name):
        def fn(_module, _inputs, out):
            out.retain_grad()
            seen[name] = out

        return fn

    policy.action_head.out_proj.register_forward_hook(hook("action"))
    policy.trajectory_head.out_proj.register_forward_hook(hook("trajectory"))
    return seen


@pytest.mark.parametrize("on_padding", [True, False])
def test_loss_has_three_parts_and_only_real_dims_and_rows_get_gradient(on_padding):
    """Padded steps (a chunk past the episode end, holding still) are supervised by default, as the
    action expert sees them in training; ``loss_on_padding=false`` leaves them out."""
    policy, cfg = _policy("traj2action", f"loss_on_padding={str(on_padding).lower()}")
    seen = _capture_velocity_grads(policy)
    batch = synthetic_batch(cfg, 4, human_rows=1)
    batch.update({ACTION_ROWS: torch.arange(4), PLAN_ROWS: torch.arange(0)})  # every row, every block
    batch[C.ACTION_IS_PAD][0, -3:] = True
    batch[C.TRAJECTORY_IS_PAD][1, -2:] = True
    out = _loss(policy, batch)
    assert set(out) == {"loss", "trajectory_loss", "action_loss"}
    assert torch.allclose(out["loss"], out["trajectory_loss"] + out["action_loss"])
    out["loss"].backward()

    g = seen["action"].grad  # (B, H, max_action_dim): velocities of the H action tokens
    real = torch.zeros_like(g, dtype=torch.bool)
    real[:3, :, : cfg.action_dim] = True  # robot rows, real dims ...
    real[0, -3:, : cfg.action_dim] = on_padding  # ... and the padded steps only when supervised
    assert not g[~real].any()
    assert (g[real] != 0).float().mean() > 0.99

    g = seen["trajectory"].grad
    real = torch.zeros_like(g, dtype=torch.bool)
    real[:, :, : cfg.trajectory_dim] = True  # human rows count for the trajectory
    real[1, -2:, : cfg.trajectory_dim] = on_padding
    assert not g[~real].any()
    assert (g[real] != 0).float().mean() > 0.99


@pytest.mark.parametrize("variant", ["traj2action", "shared_expert"])
def test_rows_without_actions_skip_the_action_blocks_with_the_same_loss_and_gradients(variant):
    """Training runs human rows over P, S' and T alone (``prepare_training_batch``): the same losses and the
    same gradients as the whole sequence for every row, prefix dropping on."""
    policy, cfg = _policy(variant, "traj_to_action_mask_prob=0.5")
    batch = synthetic_batch(cfg, 6, human_rows=2)
    batch[C.HAS_ACTION] = torch.tensor([True, False, True, True, False, True])
    prepared = policy.prepare_training_batch(batch)
    assert prepared[ACTION_ROWS].tolist() == [0, 2, 3, 5] and prepared[PLAN_ROWS].tolist() == [1, 4]
    whole = {**batch, ACTION_ROWS: torch.arange(6), PLAN_ROWS: torch.arange(0)}  # every row, every block
    results = []
    for b in (batch, whole):
        out = _loss(policy, b)
        out["loss"].backward()
        results.append((out, {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}))
        policy.zero_grad(set_to_none=True)
    (split, split_grads), (ref, ref_grads) = results
    for key in ref:
        torch.testing.assert_close(split[key], ref[key], atol=1e-6, rtol=1e-5)
    assert split_grads.keys() == ref_grads.keys()
    for name, g in ref_grads.items():
        torch.testing.assert_close(split_grads[name], g, atol=1e-6, rtol=1e-4, msg=name)


def test_loss_weights_scale_the_two_parts():
    policy, cfg = _policy("traj2action", "trajectory_loss_weight=0.3", "action_loss_weight=0.7")
    out = _loss(policy, synthetic_batch(cfg, 4, human_rows=1))
    assert torch.allclose(out["loss"], 0.3 * out["trajectory_loss"] + 0.7 * out["action_loss"])
    with pytest.raises(ConfigError, match="action_loss_weight"):
        _cfg("traj2action", "action_loss_weight=-1").validate()


def test_human_rows_never_produce_action_gradients():
    policy, cfg = _policy()
    batch = synthetic_batch(cfg, 3, human_rows=3)
    out = _loss(policy, batch)
    assert out["action_loss"] == 0 and out["trajectory_loss"] > 0
    out["loss"].backward()
    for name, p in policy.named_parameters():
        if name.startswith(("action_expert.", "action_head.")):
            assert p.grad is None or not p.grad.any(), name
    assert policy.trajectory_head.in_proj.weight.grad.abs().sum() > 0


def test_naive_cotrain_labels_human_rows_with_trajectory_deltas():
    policy, cfg = _policy("naive_cotrain")
    batch = synthetic_batch(cfg, 2, human_rows=1)
    has_action = batch[C.HAS_ACTION]
    act, valid = policy._action_target(batch, has_action, 2, torch.device("cpu"))
    traj, start = batch[C.TRAJECTORY][1], batch[C.TRAJECTORY_STATE][1]
    want = torch.diff(torch.cat([start[None], traj]), dim=0)
    assert torch.allclose(act[1, :, :3], want, atol=1e-6)  # unit stats: normalised == raw
    assert not valid[1, :, 3:].any() and valid[1, :, :3].all()
    assert (
        torch.allclose(act[0, :, : cfg.action_dim], batch[C.ACTION][0])
        and valid[0, :, : cfg.action_dim].all()
    )
    assert not valid[..., cfg.action_dim :].any()
    out = _loss(policy, batch)
    assert out["trajectory_loss"] == 0 and out["action_loss"] > 0


def test_the_human_action_labels_study_trains_both_experts_on_human_rows():
    """With ``human_action_labels`` a traj2action's human rows carry naive_cotrain's labels: the same action
    target, a loss on both chunks, and action gradients from human rows alone; the rows stay whole."""
    policy, cfg = _policy("traj2action", "human_action_labels=true")
    naive, _ = _policy("naive_cotrain")
    batch = synthetic_batch(cfg, 3, human_rows=3)
    has_action = batch[C.HAS_ACTION]
    got, got_ok = policy._action_target(batch, has_action, 3, torch.device("cpu"))
    want, want_ok = naive._action_target(batch, has_action, 3, torch.device("cpu"))
    assert torch.equal(got, want) and torch.equal(got_ok, want_ok) and got_ok.any()
    assert ACTION_ROWS not in policy.prepare_training_batch(synthetic_batch(cfg, 2, human_rows=1))
    out = _loss(policy, batch)
    assert out["action_loss"] > 0 and out["trajectory_loss"] > 0
    out["loss"].backward()
    assert policy.action_head.in_proj.weight.grad.abs().sum() > 0
    with pytest.raises(ConfigError, match="human_action_labels needs a variant that trains on human rows"):
        _cfg("baseline", "human_action_labels=true").validate()


@pytest.mark.parametrize("variant", VARIANTS)
def test_cached_sampling_equals_uncached_and_noise_makes_it_deterministic(variant):
    """The cached prefix is computed without any suffix, the uncached pass with it: their equality is the
    proof, through the network, that the prefix never reads the suffix."""
    policy, cfg = _policy(variant)
    policy.eval()
    obs = synthetic_batch(cfg, 2)
    a = policy.sample(obs, noise=_noise(cfg, 2))
    b = policy.sample(obs, noise=_noise(cfg, 2), use_cache=False)
    c = policy.sample(obs, noise=_noise(cfg, 2))
    reference, _ = _policy(variant, "denoise_kernel=reference")  # the training forward, prefix cached
    r = reference.eval().sample(obs, noise=_noise(cfg, 2))
    for k in a:
        assert torch.allclose(a[k], r[k], atol=1e-5), k
    assert set(a) == ({"action", "trajectory"} if cfg.has_trajectory_expert else {"action"})
    assert a["action"].shape == (2, cfg.chunk, cfg.action_dim)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-5), k
        assert torch.equal(a[k], c[k])
    if "trajectory" in a:
        assert a["trajectory"].shape == (2, cfg.chunk, cfg.trajectory_dim)
    d = policy.sample(obs, noise=_noise(cfg, 2, seed=1))
    assert not torch.allclose(d["action"], a["action"])


def test_plan_positions_track_the_sampled_plan_and_keep_rotation_and_gripper():
    """With ``plan_positions`` the chunk's summed position deltas walk the plan point by point from the
    current endpoint, no step longer than ``plan_step_limit_m``; rotation and gripper are the action
    expert's, and the plan itself is unchanged."""
    policy, cfg = _policy("traj2action")
    free, _ = _policy("traj2action", "plan_positions=true", "plan_step_limit_m=100")
    limited, _ = _policy("traj2action", "plan_positions=true")
    obs = synthetic_batch(cfg, 2)
    a = policy.eval().sample(obs, noise=_noise(cfg, 2))
    b = free.eval().sample(obs, noise=_noise(cfg, 2))
    c = limited.eval().sample(obs, noise=_noise(cfg, 2))
    for out in (b, c):
        torch.testing.assert_close(out["trajectory"], a["trajectory"])
        torch.testing.assert_close(out["action"][..., 3:], a["action"][..., 3:])
    walked = obs[C.TRAJECTORY_STATE][:, None] + torch.cumsum(b["action"][..., :3], dim=1)
    torch.testing.assert_close(walked, b["trajectory"], atol=1e-5, rtol=0)
    steps = c["action"][..., :3].norm(dim=-1)  # unit stats: the plan lies metres from the start
    assert steps.max() <= 0.03 + 1e-6 and steps.min() > 0.03 - 1e-4
    # A plan that starts at the endpoint and moves slower than the limit is executed exactly.
    start = torch.tensor([[0.4, 0.0, 0.3]])
    slow = start[:, None] + torch.arange(1, cfg.chunk + 1)[None, :, None] * torch.tensor([0.01, 0.0, -0.02])
    steps = limited.executed_action({C.TRAJECTORY_STATE: start}, a["action"][:1], slow)[..., :3]
    torch.testing.assert_close(start[:, None] + steps.cumsum(1), slow)
    with pytest.raises(ConfigError, match="plan_positions needs a trajectory expert"):
        _cfg("baseline", "plan_positions=true").validate()
    with pytest.raises(ConfigError, match="plan_step_limit_m must be finite and > 0"):
        _cfg("traj2action", "plan_step_limit_m=0").validate()


def test_an_endpoint_frame_trains_on_displacements_and_samples_world_points():
    """``trajectory_frame=endpoint``: the tokens are the points less the current endpoint over the std (the
    training target and RTC's guide alike), and samples come back in the world frame."""
    world, cfg = _policy("traj2action")
    rel, rcfg = _policy("traj2action", "trajectory_frame=endpoint")
    batch = synthetic_batch(cfg, 3, human_rows=1)
    points, start = batch[C.TRAJECTORY], batch[C.TRAJECTORY_STATE]
    _, std = rel._stat(C.TRAJECTORY, points.device)
    target, _ = rel._trajectory_target(batch, 3, points.device)
    torch.testing.assert_close(target[..., :3], (points - start[:, None]) / std)
    torch.testing.assert_close(rel.trajectory_out(batch, rel.trajectory_in(batch, points)), points)
    torch.testing.assert_close(world.trajectory_out(batch, world.trajectory_in(batch, points)), points)
    moved = {**batch, C.TRAJECTORY_STATE: start + 0.5}  # the same tokens mean points 0.5 m further
    x = rel.trajectory_in(batch, points)
    torch.testing.assert_close(rel.trajectory_out(moved, x), points + 0.5)
    torch.testing.assert_close(world.trajectory_out(moved, x), world.trajectory_out(batch, x))
    out = rel.eval().sample(batch, noise=_noise(rcfg, 3))
    assert out["trajectory"].shape == (3, rcfg.chunk, 3)
    with pytest.raises(ConfigError, match="trajectory_frame must be one of"):
        _cfg("traj2action", "trajectory_frame=camera").validate()


def test_an_endpoint_step_frame_normalises_each_steps_offset_by_its_own_stats():
    """``trajectory_frame=endpoint_step``: token k is point k less the endpoint, less step k's mean offset,
    over step k's std (``trajectory_offset``, (H, 3) flattened); an RTC prefix of L points uses the first
    L steps; samples come back in the world frame; a checkpoint without the stats is refused."""
    cfg = _cfg("traj2action", "trajectory_frame=endpoint_step")
    stats = unit_stats(cfg)
    h = cfg.chunk
    mean = torch.linspace(0.0, 0.2, h * 3).view(h, 3)
    std = torch.linspace(0.01, 0.1, h * 3).view(h, 3)
    stats[C.TRAJECTORY_OFFSET] = {"mean": mean.flatten().tolist(), "std": std.flatten().tolist()}
    torch.manual_seed(0)
    policy = build_policy(cfg, stats)
    batch = synthetic_batch(cfg, 3, human_rows=1)
    points, start = batch[C.TRAJECTORY], batch[C.TRAJECTORY_STATE]
    expected = (points - start[:, None] - mean) / std
    target, _ = policy._trajectory_target(batch, 3, points.device)
    torch.testing.assert_close(target[..., :3], expected)
    torch.testing.assert_close(policy.trajectory_in(batch, points[:, :4]), expected[:, :4])  # a prefix
    torch.testing.assert_close(policy.trajectory_out(batch, policy.trajectory_in(batch, points)), points)
    moved = {**batch, C.TRAJECTORY_STATE: start + 0.5}  # the same tokens mean points 0.5 m further
    torch.testing.assert_close(policy.trajectory_out(moved, expected), points + 0.5)
    assert policy.eval().sample(batch, noise=_noise(cfg, 3))["trajectory"].shape == points.shape
    del stats[C.TRAJECTORY_OFFSET]
    with pytest.raises(InputError, match="stats have no 'trajectory_offset'"):
        build_policy(cfg, stats)


def test_stacked_expert_weights_are_reused_until_a_weight_changes():
    policy, cfg = _policy("traj2action")
    policy.eval()
    obs = synthetic_batch(cfg, 1)
    before = policy.sample(obs, noise=_noise(cfg, 1))
    stacked = policy._stacked
    policy.sample(obs, noise=_noise(cfg, 1))
    assert policy._stacked is stacked  # no re-stacking between chunks
    with torch.no_grad():
        policy.trajectory_expert.layers[0].mlp.down_proj.weight.mul_(3.0)  # as an optimiser step would
    cached = policy.sample(obs, noise=_noise(cfg, 1))
    uncached = policy.sample(obs, noise=_noise(cfg, 1), use_cache=False)
    assert policy._stacked is not stacked
    assert not torch.allclose(cached["trajectory"], before["trajectory"])
    for k in cached:
        assert torch.allclose(cached[k], uncached[k], atol=1e-5), k


@pytest.mark.parametrize("dtype", [None, torch.bfloat16])
def test_prepared_expert_weights_match_plain_linears_and_follow_new_observations(monkeypatch, dtype):
    """The oneDNN-packed projections (CPU) agree with plain ``F.linear`` ones, and a second observation
    is sampled from its own prefix, not the previous chunk's."""
    policy, cfg = _policy("traj2action")
    policy.eval()
    obs, other = synthetic_batch(cfg, 2), synthetic_batch(cfg, 2, seed=1, task="open the drawer")
    first = policy.sample(obs, noise=_noise(cfg, 2), autocast_dtype=dtype)
    packed = policy.sample(other, noise=_noise(cfg, 2), autocast_dtype=dtype)
    uncached = policy.sample(other, noise=_noise(cfg, 2), autocast_dtype=dtype, use_cache=False)
    monkeypatch.setattr(backbone, "_packs", lambda device, dtype: False)
    policy._stacked = None
    plain = policy.sample(other, noise=_noise(cfg, 2), autocast_dtype=dtype)
    assert not any(p.packed for p in policy._stacked[1].qkv[0])
    atol = 1e-5 if dtype is None else 5e-3  # bf16: the fused GELU rounds once instead of twice
    for k in packed:
        assert (packed[k] - first[k]).abs().max() > 10 * atol, k
        assert torch.allclose(packed[k], plain[k], atol=atol), k
        assert torch.allclose(packed[k], uncached[k], atol=atol), k


def test_sample_unnormalises_with_the_stats():
    cfg = _cfg()
    stats = unit_stats(cfg)
    torch.manual_seed(0)
    plain = build_policy(cfg, stats).eval()
    shifted_stats = json.loads(json.dumps(stats))
    shifted_stats[C.ACTION] = {"mean": [10.0] * 7, "std": [2.0] * 7}
    shifted_stats[C.TRAJECTORY] = {"mean": [1.0, 2.0, 3.0], "std": [0.5] * 3}
    shifted = build_policy(cfg, shifted_stats).eval()
    shifted.load_state_dict(plain.state_dict())
    obs = synthetic_batch(cfg, 1)
    a, b = plain.sample(obs, noise=_noise(cfg, 1)), shifted.sample(obs, noise=_noise(cfg, 1))
    assert torch.allclose(b["action"], a["action"] * 2.0 + 10.0, atol=1e-5)
    assert torch.allclose(b["trajectory"], a["trajectory"] * 0.5 + torch.tensor([1.0, 2.0, 3.0]), atol=1e-5)


def test_bf16_autocast_sampling_and_training_run_and_stay_close():
    policy, cfg = _policy()
    obs = synthetic_batch(cfg, 2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = _loss(policy, obs)["loss"]
    loss.backward()
    assert torch.isfinite(loss)
    policy.eval()
    f32 = policy.sample(obs, noise=_noise(cfg, 2))
    bf16 = policy.sample(obs, noise=_noise(cfg, 2), autocast_dtype=torch.bfloat16)
    assert bf16["action"].dtype == torch.float32
    assert (bf16["action"] - f32["action"]).abs().max() < 0.1


def test_freeze_vision_by_config():
    frozen, cfg = _policy("traj2action", "freeze_vision=true")
    assert not any(p.requires_grad for p in frozen.vision.parameters())
    _loss(frozen, synthetic_batch(cfg, 2))["loss"].backward()
    assert all(p.grad is None for p in frozen.vision.parameters())
    assert frozen.projector.weight.grad is not None
    trained, cfg = _policy()
    _loss(trained, synthetic_batch(cfg, 2))["loss"].backward()
    assert trained.vision.patch_embedding.weight.grad.abs().sum() > 0


def test_environment_state_prefix_without_images():
    policy, cfg = _policy("traj2action", "use_images=false")
    assert not hasattr(policy, "vision")
    policy.eval()
    obs = synthetic_batch(cfg, 2)
    assert not any(k.startswith(C.IMAGE_PREFIX) for k in obs)
    a = policy.sample(obs, noise=_noise(cfg, 2))
    moved = dict(obs, **{C.ENVIRONMENT_STATE: obs[C.ENVIRONMENT_STATE] + 1.0})
    assert not torch.allclose(policy.sample(moved, noise=_noise(cfg, 2))["action"], a["action"])
    with pytest.raises(ConfigError, match="environment_state_dim"):
        _cfg("traj2action", "use_images=false", "environment_state_dim=0").validate()


@pytest.mark.parametrize("variant", ["traj2action", "naive_cotrain"])
def test_the_embodiment_token_tells_human_rows_from_the_robots_and_inference_is_the_robots(variant):
    policy, cfg = _policy(variant, "use_images=false", "embodiment_token=true")
    policy.eval()
    batch = synthetic_batch(cfg, 4)  # rows 0-1 robot, 2-3 human
    batch[C.HAS_ACTION] = torch.tensor([True, True, False, False])
    plain, _ = _policy(variant, "use_images=false")
    prefix, valid = policy.embed_prefix(batch)
    assert prefix.shape[1] == plain.embed_prefix(batch)[0].shape[1] + 1 and valid.all()
    token = prefix[:, cfg.environment_state_tokens]  # (B, W): after the environment-state tokens
    assert torch.equal(token[0], token[1]) and torch.equal(token[2], token[3])
    assert not torch.allclose(token[0], token[2])
    observation = {k: v for k, v in batch.items() if k != C.HAS_ACTION}
    robot = dict(batch, **{C.HAS_ACTION: torch.ones(4, dtype=torch.bool)})
    assert torch.equal(policy.embed_prefix(observation)[0], policy.embed_prefix(robot)[0])
    policy.train()
    _loss(policy, batch)["loss"].backward()
    grad = policy.embodiment_embed.weight.grad
    assert grad is not None and (grad.abs().sum(1) > 0).all()  # both embodiments' embeddings learn


def test_a_missing_camera_is_an_all_minus_one_masked_image():
    policy, cfg = _policy()
    policy.eval()
    obs = synthetic_batch(cfg, 2)
    absent = {k: v for k, v in obs.items() if not k.endswith(".ego")}
    masked = dict(obs)
    masked[C.IMAGE_PREFIX + "ego"] = torch.full_like(obs[C.IMAGE_PREFIX + "ego"], -1.0)
    masked[C.IMAGE_MASK_PREFIX + "ego"] = torch.zeros(2, dtype=torch.bool)
    a = policy.sample(absent, noise=_noise(cfg, 2))
    b = policy.sample(masked, noise=_noise(cfg, 2))
    assert torch.allclose(a["action"], b["action"], atol=1e-6)
    # A masked camera is ignored whatever its pixels are.
    masked[C.IMAGE_PREFIX + "ego"] = torch.rand_like(obs[C.IMAGE_PREFIX + "ego"])
    assert torch.allclose(policy.sample(masked, noise=_noise(cfg, 2))["action"], b["action"], atol=1e-6)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        (C.STATE, torch.zeros(2, 7), "observation.state.*shape"),
        (C.IMAGE_PREFIX + "left", torch.zeros(2, 3, 16, 16), "observation.images.left.*shape"),
        (C.IMAGE_PREFIX + "left", torch.zeros(2, 3, 32, 32, dtype=torch.uint8), "uint8"),
        (C.STATE, torch.full((2, 8), float("nan")), "observation.state.*NaN"),
        (C.TRAJECTORY_STATE, torch.zeros(2, 2), "trajectory_state.*shape"),
        (C.TASK, ["only one"], "task"),
        (C.LANGUAGE_TOKENS, torch.zeros(3, 5, dtype=torch.long), "language.tokens.*come together"),
    ],
)
def test_bad_observations_fail_naming_the_key(key, value, message):
    policy, cfg = _policy()
    obs = synthetic_batch(cfg, 2)
    obs[key] = value
    with pytest.raises(InputError, match=message):
        policy.sample(obs)


def test_pre_tokenized_prompts_give_the_same_prefix_as_strings():
    """``with_tokens`` (run before a compiled loss) is the tokenization ``embed_prefix`` does itself."""
    policy, cfg = _policy()
    obs = synthetic_batch(cfg, 3)
    obs[C.TASK] = ["pick", "blue tray", "push"]
    tokens = policy.with_tokens(obs)
    assert tokens[C.LANGUAGE_TOKENS].shape == tokens[C.LANGUAGE_MASK].shape == (3, 11)  # BOS + 9 + newline
    assert tokens[C.LANGUAGE_MASK].sum(1).tolist() == [6, 11, 6]
    assert policy.with_tokens(tokens) is tokens
    with torch.no_grad():
        for a, b in zip(policy.embed_prefix(obs), policy.embed_prefix(tokens), strict=True):
            assert torch.equal(a, b)


def test_bad_noise_and_stats_fail_clearly():
    policy, cfg = _policy()
    obs = synthetic_batch(cfg, 2)
    with pytest.raises(InputError, match=r"noise\['action'\]"):
        policy.sample(obs, noise={"action": torch.zeros(2, 3, 3), "trajectory": _noise(cfg, 2)["trajectory"]})
    with pytest.raises(InputError, match="noise has no 'trajectory'"):
        policy.sample(obs, noise={"action": _noise(cfg, 2)["action"]})
    stats = unit_stats(cfg)
    del stats[C.TRAJECTORY]
    with pytest.raises(InputError, match="trajectory"):
        build_policy(cfg, stats)
    stats = unit_stats(cfg)
    stats[C.ACTION]["std"] = [1.0] * 6
    with pytest.raises(InputError, match=r"stats\['action'\]\['std'\] has 6 values"):
        build_policy(cfg, stats)


def test_checkpoint_round_trip_is_self_contained(tmp_path):
    policy, cfg = _policy()
    policy.eval()
    obs = synthetic_batch(cfg, 2)
    want = policy.sample(obs, noise=_noise(cfg, 2))
    save_pretrained(policy, tmp_path / "ckpt")
    assert {p.name for p in (tmp_path / "ckpt").iterdir()} == {
        "model.safetensors",
        "config.json",
        "stats.json",
        "tokenizer",
    }
    loaded = load_pretrained(tmp_path / "ckpt", expected=cfg).eval()
    got = loaded.sample(obs, noise=_noise(cfg, 2))
    for k in want:
        assert torch.equal(got[k], want[k])
    assert loaded.stats == policy.stats


def test_checkpoint_mismatches_fail_naming_them(tmp_path):
    policy, _ = _policy()
    save_pretrained(policy, tmp_path)
    with pytest.raises(CheckpointError, match="variant: 'baseline' != 'traj2action'"):
        load_pretrained(tmp_path, expected=_cfg("baseline"))
    with pytest.raises(CheckpointError, match=r"vlm\.width"):
        load_pretrained(tmp_path, expected=MODEL_PRESETS["small"])

    meta = json.loads((tmp_path / "config.json").read_text())
    meta["model"]["variant"] = "baseline"  # weights of one variant under another's config
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="unexpected keys: trajectory_"):
        load_pretrained(tmp_path)

    save_pretrained(policy, tmp_path)
    data = (tmp_path / "model.safetensors").read_bytes()
    (tmp_path / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"model\.safetensors"):
        load_pretrained(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config\.json"):
        load_pretrained(tmp_path)
    with pytest.raises(CheckpointError, match="not a traj2action checkpoint"):
        load_pretrained(tmp_path / "nowhere")


def test_overfitting_a_handful_of_samples_drives_both_losses_near_zero():
    """Four samples (one human), 800 AdamW steps on one thread (~10 s): both losses fall below a fifth of
    their start, and sampling reproduces the memorised chunks (data variance is 1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matrices: one thread is faster and immune to a busy machine
    try:
        policy, cfg = _policy("traj2action", "traj_to_action_mask_prob=0")
        batch = synthetic_batch(cfg, 4, human_rows=1)
        opt = torch.optim.AdamW(policy.parameters(), lr=3e-3, weight_decay=0.0)

        def mean_losses(seed):
            runs = [_loss(policy, batch, seed=seed + i) for i in range(8)]
            return {k: float(torch.stack([r[k].detach() for r in runs]).mean()) for k in runs[0]}

        first = mean_losses(10_000)
        for step in range(800):
            opt.zero_grad()
            _loss(policy, batch, seed=step)["loss"].backward()
            opt.step()
        last = mean_losses(10_000)
        assert last["trajectory_loss"] < 0.2 * first["trajectory_loss"]
        assert last["action_loss"] < 0.2 * first["action_loss"]
        policy.eval()
        torch.manual_seed(0)
        out = policy.sample(batch)
        assert (out["action"][:3] - batch[C.ACTION][:3]).pow(2).mean() < 0.2
        assert (out["trajectory"] - batch[C.TRAJECTORY]).pow(2).mean() < 0.2
    finally:
        torch.set_num_threads(threads)


def test_cpu_training_attention_equals_sdpa_with_grouped_heads_and_a_mask():
    """The grouped-matmul attention the CPU trains with is SDPA's (values and gradients); without
    gradients it is SDPA itself."""
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(0)
    q = torch.randn(3, 4, 7, 8, generator=g, requires_grad=True)
    k = torch.randn(3, 2, 9, 8, generator=g, requires_grad=True)
    v = torch.randn(3, 2, 9, 8, generator=g, requires_grad=True)
    allowed = torch.rand(3, 7, 9, generator=g) > 0.4
    allowed[..., 0] = True
    bias = backbone.additive_mask(allowed, torch.float32)
    ours = backbone.attention(q, k, v, bias)
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, enable_gqa=True)
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-5)
    w = torch.randn(ref.shape, generator=g)
    grads = torch.autograd.grad((ours * w).sum(), (q, k, v))
    ref_grads = torch.autograd.grad((ref * w).sum(), (q, k, v))
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_a_trajectory_time_lead_lets_the_plan_run_ahead():
    """Off by default (one t for both chunks, the paper). With a lead the trajectory chunk is less noisy
    than the actions, clean once they reach t = lead; its loss skips rows it has no noise left to learn."""
    policy, cfg = _policy("traj2action")
    t = torch.tensor([1.0, 0.75, 0.5, 0.25])
    assert torch.equal(policy.trajectory_time(t), t)
    lead, _ = _policy("traj2action", "trajectory_time_lead=0.5")
    torch.testing.assert_close(lead.trajectory_time(t), torch.tensor([1.0, 0.5, 0.001, 0.001]))
    out = lead.sample(synthetic_batch(cfg, 2), noise=_noise(cfg, 2))
    assert torch.isfinite(out["trajectory"]).all() and torch.isfinite(out["action"]).all()
    loss = _loss(lead, synthetic_batch(cfg, 4, human_rows=1))
    assert torch.isfinite(loss["trajectory_loss"])
    with pytest.raises(ConfigError, match="trajectory_time_lead"):
        _cfg("traj2action", "trajectory_time_lead=1").validate()


def test_plan_rows_past_the_lead_draw_the_trajectory_time_itself():
    """With plan_rows_past_lead a row without actions never gets a plan already clean: its trajectory
    time is the drawn time; rows with actions keep theirs. It needs a lead."""
    has_action = torch.tensor([True, False] * 64)
    off, _ = _policy("traj2action", "trajectory_time_lead=0.5")
    on, _ = _policy("traj2action", "trajectory_time_lead=0.5", "plan_rows_past_lead=true")
    torch.manual_seed(0)
    drawn = off.training_time(has_action)
    torch.manual_seed(0)
    moved = on.training_time(has_action)
    assert torch.equal(moved[has_action], drawn[has_action])
    assert (moved[~has_action] > 0.5).all() and (drawn[~has_action] <= 0.5).any()
    torch.testing.assert_close(on.trajectory_time(moved)[~has_action], drawn[~has_action])
    with pytest.raises(ConfigError, match="plan_rows_past_lead needs trajectory_time_lead"):
        _cfg("traj2action", "plan_rows_past_lead=true").validate()


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("stats_nan", r"stats\.json: stats\['observation\.state'\]\['std'\] is not finite"),
        ("stats_list", r"stats\.json: stats have no"),
        ("stats_torn", r"stats\.json: normalisation stats is not valid JSON"),
        ("depth_zero", r"config\.json: vlm\.depth must be >= 1"),
        ("weights_nan", r"model\.safetensors: 1 tensors hold NaN or inf"),
    ],
)
def test_a_damaged_checkpoint_is_refused_naming_its_file(tmp_path, damage, message):
    from safetensors.torch import load_file, save_file

    policy, _ = _policy()
    save_pretrained(policy, tmp_path)
    stats = json.loads((tmp_path / "stats.json").read_text())
    meta = json.loads((tmp_path / "config.json").read_text())
    if damage == "stats_nan":
        stats[C.STATE]["std"][0] = float("nan")
        (tmp_path / "stats.json").write_text(json.dumps(stats))
    elif damage == "stats_list":
        (tmp_path / "stats.json").write_text("[1, 2]")
    elif damage == "stats_torn":
        (tmp_path / "stats.json").write_text(json.dumps(stats)[:30])
    elif damage == "depth_zero":
        meta["model"]["vlm"]["depth"] = 0
        (tmp_path / "config.json").write_text(json.dumps(meta))
    else:
        tensors = load_file(str(tmp_path / "model.safetensors"))
        key = next(iter(tensors))
        tensors[key] = torch.full_like(tensors[key], float("nan"))
        save_file(tensors, str(tmp_path / "model.safetensors"), metadata={"format": "traj2action"})
    with pytest.raises(CheckpointError, match=message):
        load_pretrained(tmp_path)
