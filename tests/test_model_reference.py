"""Our Gemma / SigLIP / PaliGemma / pi0 math against ``transformers`` holding the same weights.

The reference is a tiny pi0 built from transformers' PaliGemma and Gemma modules, laid out like LeRobot's
``PI0Pytorch`` (``paligemma_with_expert.{paligemma,gemma_expert}``, ``state_proj``, ``action_*``). Its
state dict, renamed to the published ``lerobot/pi0_base`` names, is the weight file our loader reads.
Tolerance: float32, max abs difference <= 2e-5 (outputs are O(1)).
"""

from __future__ import annotations

import math

import pytest
import torch
from safetensors.torch import save_file
from torch import nn
from transformers import GemmaConfig as HFGemmaConfig
from transformers import GemmaForCausalLM, PaliGemmaConfig, PaliGemmaForConditionalGeneration
from transformers.cache_utils import DynamicCache

from traj2action.config import override
from traj2action.model import MODEL_PRESETS, CheckpointError, build_policy, load_pi0_weights, required_stats
from traj2action.model.backbone import mot_forward
from traj2action.model.masks import positions

ATOL = 2e-5
CFG = override(MODEL_PRESETS["tiny"], ["environment_state_dim=0", "vocab_size=300"])


def _stats(cfg):
    return {k: {"mean": [0.1] * n, "std": [2.0] * n} for k, n in required_stats(cfg).items()}


def _gemma_kwargs(g, vocab):
    return dict(
        hidden_size=g.width,
        intermediate_size=g.mlp_dim,
        num_attention_heads=g.num_heads,
        num_key_value_heads=g.num_kv_heads,
        head_dim=g.head_dim,
        num_hidden_layers=g.depth,
        vocab_size=vocab,
        hidden_activation="gelu_pytorch_tanh",
    )


def _hf_pi0(cfg) -> nn.Module:
    torch.manual_seed(0)
    v = cfg.vision
    vision = dict(
        model_type="siglip_vision_model",
        hidden_size=v.width,
        intermediate_size=v.mlp_dim,
        num_attention_heads=v.num_heads,
        num_hidden_layers=v.depth,
        image_size=v.image_size,
        patch_size=v.patch_size,
        vision_use_head=False,
    )
    text = dict(model_type="gemma", **_gemma_kwargs(cfg.vlm, cfg.vocab_size))
    pg_cfg = PaliGemmaConfig(text_config=text, vision_config=vision, projection_dim=cfg.vlm.width)
    ref = nn.Module()
    ref.paligemma_with_expert = nn.Module()
    ref.paligemma_with_expert.paligemma = PaliGemmaForConditionalGeneration(pg_cfg)
    expert = GemmaForCausalLM(HFGemmaConfig(**_gemma_kwargs(cfg.expert, cfg.vocab_size)))
    expert.model.embed_tokens = None  # as in pi0: the expert reads embeddings
    ref.paligemma_with_expert.gemma_expert = expert
    w = cfg.expert.width
    ref.state_proj = nn.Linear(cfg.max_state_dim, w)
    ref.action_in_proj = nn.Linear(cfg.max_action_dim, w)
    ref.action_out_proj = nn.Linear(w, cfg.max_action_dim)
    ref.action_time_mlp_in = nn.Linear(2 * w, w)
    ref.action_time_mlp_out = nn.Linear(w, w)
    with torch.no_grad():
        for p in ref.parameters():
            p.normal_(0.0, 0.2)
    return ref.eval()


def _pi0_file_state(ref: nn.Module) -> dict[str, torch.Tensor]:
    """transformers-5 names -> the published names (SigLIP under ``vision_tower.vision_model.``)."""
    old = "paligemma_with_expert.paligemma.model.vision_tower."
    out = {}
    for k, t in ref.state_dict().items():
        key = old + "vision_model." + k[len(old) :] if k.startswith(old) else k
        out[key] = t.clone().contiguous()
    return out


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    ref = _hf_pi0(CFG)
    path = tmp_path_factory.mktemp("pi0") / "model.safetensors"
    save_file(_pi0_file_state(ref), str(path))
    policy = build_policy(CFG, _stats(CFG)).eval()
    report = load_pi0_weights(policy, path.parent)
    return ref, policy, report, path


def _causal(b: int, n: int) -> torch.Tensor:
    return torch.tril(torch.ones(n, n, dtype=torch.bool))[None].expand(b, n, n)


def test_pi0_layout_loads_every_key_and_copies_action_expert_into_trajectory_expert(loaded):
    _, policy, report, _ = loaded
    assert report["new"] == []
    assert any(k.startswith("trajectory_expert.") for k in report["copied"])
    assert any(k.startswith("trajectory_head.") for k in report["copied"])
    for (ka, a), (kt, t) in zip(
        policy.action_expert.state_dict().items(), policy.trajectory_expert.state_dict().items(), strict=True
    ):
        assert ka == kt and torch.equal(a, t)
    d = CFG.max_trajectory_dim  # the padded trajectory dims take the leading block of the action head
    assert torch.equal(policy.trajectory_head.in_proj.weight, policy.action_head.in_proj.weight[:, :d])
    assert torch.equal(policy.trajectory_head.out_proj.bias, policy.action_head.out_proj.bias[:d])


def test_siglip_and_projector_match_paligemma_image_features(loaded):
    ref, policy, _, _ = loaded
    img = torch.rand(2, 3, CFG.vision.image_size, CFG.vision.image_size) * 2 - 1
    with torch.no_grad():
        want = ref.paligemma_with_expert.paligemma.model.get_image_features(pixel_values=img).pooler_output
        got = policy.projector(policy.vision(img))
    assert got.shape == want.shape
    assert (got - want).abs().max() < ATOL


def test_vlm_stack_matches_gemma_language_model(loaded):
    ref, policy, _, _ = loaded
    ids = torch.randint(0, CFG.vocab_size, (2, 11))
    with torch.no_grad():
        want = ref.paligemma_with_expert.paligemma.model.language_model(input_ids=ids).last_hidden_state
        x = policy.embed_tokens(ids) * math.sqrt(CFG.vlm.width)
        valid = torch.ones(2, 11, dtype=torch.bool)
        # PaliGemma's language model attends bidirectionally (prefix-LM), as pi0's P block does.
        (got,), _ = mot_forward([policy.vlm], [x], torch.ones(2, 11, 11, dtype=torch.bool), positions(valid))
    assert (got - want).abs().max() < ATOL


def test_expert_stack_matches_gemma_model(loaded):
    ref, policy, _, _ = loaded
    x = torch.randn(2, 9, CFG.expert.width)
    with torch.no_grad():
        want = ref.paligemma_with_expert.gemma_expert.model(inputs_embeds=x).last_hidden_state
        (got,), _ = mot_forward(
            [policy.action_expert], [x], _causal(2, 9), positions(torch.ones(2, 9, dtype=bool))
        )
    assert (got - want).abs().max() < ATOL


def test_cached_expert_pass_matches_gemma_with_prefix_cache(loaded):
    """pi0's denoising step: expert tokens attend the cached keys/values of the bidirectional prefix."""
    ref, policy, _, _ = loaded
    b, lp, ls = 2, 7, 5
    prefix, suffix = torch.randn(b, lp, CFG.vlm.width), torch.randn(b, ls, CFG.expert.width)
    pos = torch.arange(lp + ls)[None].expand(b, -1)
    with torch.no_grad():
        lm = ref.paligemma_with_expert.paligemma.model.language_model
        cache = DynamicCache(config=lm.config)
        lm(inputs_embeds=prefix, position_ids=pos[:, :lp], cache=cache, use_cache=True)
        mask4d = torch.ones(b, 1, ls, lp + ls, dtype=torch.bool)
        want = ref.paligemma_with_expert.gemma_expert.model(
            inputs_embeds=suffix,
            attention_mask=mask4d,
            position_ids=pos[:, lp:],
            cache=cache,
            use_cache=False,
        ).last_hidden_state
        prefix_mask = torch.ones(b, lp, lp, dtype=torch.bool)
        _, kv = mot_forward([policy.vlm], [prefix], prefix_mask, pos[:, :lp], return_cache=True)
        full = torch.ones(b, ls, lp + ls, dtype=torch.bool)
        (got,), _ = mot_forward([policy.action_expert], [suffix], full, pos[:, lp:], past=kv)
    assert (got - want).abs().max() < ATOL


def test_missing_unexpected_and_misshaped_pi0_keys_fail_by_name(loaded, tmp_path):
    ref, _, _, _ = loaded
    state = _pi0_file_state(ref)
    gone = "paligemma_with_expert.gemma_expert.model.layers.0.mlp.up_proj.weight"
    broken = {k: v for k, v in state.items() if k != gone}
    broken["paligemma_with_expert.extra_head.weight"] = torch.zeros(2)
    save_file(broken, str(tmp_path / "model.safetensors"))
    with pytest.raises(CheckpointError) as err:
        load_pi0_weights(build_policy(CFG, _stats(CFG)), tmp_path)
    assert gone in str(err.value) and "extra_head" in str(err.value)

    wider = override(CFG, ["expert.mlp_dim=48"])
    save_file(state, str(tmp_path / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"wrong shapes.*gate_proj"):
        load_pi0_weights(build_policy(wider, _stats(wider)), tmp_path)

    (tmp_path / "model.safetensors").write_bytes(b"\x00\x01 not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_pi0_weights(build_policy(CFG, _stats(CFG)), tmp_path)


def test_baseline_loads_pi0_with_nothing_left_over(loaded):
    _, _, _, path = loaded
    cfg = override(CFG, ["variant=baseline"])
    policy = build_policy(cfg, _stats(cfg))
    report = load_pi0_weights(policy, path)
    assert report["copied"] == [] and report["new"] == []
    assert not any("trajectory" in k for k in policy.state_dict())


def test_model_prefix_and_older_time_mlp_names_are_accepted(loaded, tmp_path):
    ref, policy, _, _ = loaded
    state = {
        "model." + k.replace("action_time_mlp_", "time_mlp_"): v for k, v in _pi0_file_state(ref).items()
    }
    save_file(state, str(tmp_path / "model.safetensors"))
    other = build_policy(CFG, _stats(CFG))
    load_pi0_weights(other, tmp_path)
    for (k, a), b in zip(policy.state_dict().items(), other.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
