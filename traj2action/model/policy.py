"""The Traj2Action policy: pi0 plus a Trajectory Expert, trained and co-sampled by flow matching.

Batches arrive in physical units (docs/architecture.md, sample table); the policy normalises with the
stats it was built with and unnormalises what it returns. Token blocks are P (images, environment state,
language), S' + T (trajectory expert) and S + A (action expert); see ``masks`` for who attends whom.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from traj2action import constants as C
from traj2action.model.backbone import StackedExperts, mot_forward, stack_experts, stacked_forward
from traj2action.model.config import ModelConfig
from traj2action.model.layers import GemmaStack, RMSNorm, SiglipVision, sinusoidal_time_embedding
from traj2action.model.masks import S_TRAJ, A, P, S, T, attention_mask, block_table, positions
from traj2action.model.rtc import ChunkPrefix, guided_velocities, prefix_weights
from traj2action.model.tokenizer import Tokenizer, build_tokenizer, tokenize

# Normalisation divides by max(std, STD_FLOOR). Features are in SI units (m, rad, m or rad per step); a
# dimension that varies less than this is jitter (the quaternion of a down-pointing gripper, the roll of a
# delta), and scaling it to unit variance would feed the network, and ask it for, amplified noise.
STD_FLOOR = 1e-3
# Training-batch entries ``prepare_training_batch`` adds: (n,) long indices of the rows with actions and of
# the rows without (human rows, which train the plan only). Not dataset features.
ACTION_ROWS = "rows.with_action"
PLAN_ROWS = "rows.plan_only"


class InputError(ValueError):
    """A batch or observation does not match what the policy was built for (the message names the key)."""


class FlowHead(nn.Module):
    """Noisy chunk + flow time -> tokens, and tokens -> velocity: pi0's action projections, per expert."""

    def __init__(self, max_dim: int, max_state_dim: int, width: int, min_period: float, max_period: float):
        super().__init__()
        self.state_proj = nn.Linear(max_state_dim, width)
        self.in_proj = nn.Linear(max_dim, width)
        self.time_mlp_in = nn.Linear(2 * width, width)
        self.time_mlp_out = nn.Linear(width, width)
        self.out_proj = nn.Linear(width, max_dim)
        self.periods = (min_period, max_period)

    def embed(self, x_t: Tensor, t: Tensor) -> Tensor:  # (B, H, D), (B,) -> (B, H, W)
        emb = self.in_proj(x_t)
        time = sinusoidal_time_embedding(t, emb.shape[-1], *self.periods).to(emb.dtype)
        h = torch.cat([emb, time[:, None].expand_as(emb)], dim=-1)
        return self.time_mlp_out(F.silu(self.time_mlp_in(h)))


class Traj2ActionPolicy(nn.Module):
    """Any variant of docs/model.md, chosen by ``cfg.variant``; ``baseline`` builds no trajectory side."""

    def __init__(self, cfg: ModelConfig, stats: Mapping[str, Mapping[str, list[float]]]):
        super().__init__()
        self.cfg = cfg.validate()
        self.tokenizer: Tokenizer = build_tokenizer(cfg.tokenizer, cfg.tokenizer_path, cfg.vocab_size)
        if self.tokenizer.vocab_size > cfg.vocab_size:
            raise InputError(f"tokenizer has {self.tokenizer.vocab_size} ids but vocab_size={cfg.vocab_size}")
        self.stats = _check_stats(cfg, stats)
        self._stacked: tuple[tuple, StackedExperts] | None = None  # see _stacked_experts
        self._stat_cache: dict[tuple[str, torch.device], tuple[Tensor, Tensor]] = {}

        w_vlm, w_exp = cfg.vlm.width, cfg.expert.width
        if cfg.use_images:
            self.vision = SiglipVision(cfg.vision)
            self.projector = nn.Linear(cfg.vision.width, w_vlm)
            if cfg.freeze_vision:
                self.vision.requires_grad_(False)
        if cfg.environment_state_dim:
            self.env_proj = nn.Linear(cfg.environment_state_dim, cfg.environment_state_tokens * w_vlm)
        if cfg.embodiment_token:
            self.embodiment_embed = nn.Embedding(2, w_vlm)  # 0 robot, 1 human
        self.embed_tokens = nn.Embedding(cfg.vocab_size, w_vlm)
        self.vlm = GemmaStack(cfg.vlm)
        self.action_expert = GemmaStack(cfg.expert)
        periods = (cfg.min_period, cfg.max_period)
        self.action_head = FlowHead(cfg.max_action_dim, cfg.max_state_dim, w_exp, *periods)
        if cfg.variant == "traj2action":
            self.trajectory_expert = GemmaStack(cfg.expert)
        if cfg.has_trajectory_expert:
            self.trajectory_head = FlowHead(cfg.max_trajectory_dim, cfg.max_trajectory_dim, w_exp, *periods)
        self.table = block_table(
            cfg.robot_state_attends_trajectory_state,
            cfg.action_attends_trajectory_state,
            cfg.action_attends_trajectory,
            cfg.action_attends_prefix,
        )
        init_weights(self)

    # ----- inputs -------------------------------------------------------------------------------------

    def _stat(self, key: str, dev: torch.device) -> tuple[Tensor, Tensor]:
        """Mean and floored std as float32 on ``dev``; kept out of the module so a bf16 cast never rounds them."""
        if (key, dev) not in self._stat_cache:
            entry = self.stats[key]
            mean = torch.tensor(entry["mean"], dtype=torch.float32, device=dev)
            std = torch.tensor(entry["std"], dtype=torch.float32, device=dev).clamp(min=STD_FLOOR)
            self._stat_cache[(key, dev)] = (mean, std)
        return self._stat_cache[(key, dev)]

    def cache_stats(self, dev: torch.device) -> None:
        """Every normalisation statistic on ``dev`` now, so that a compiled graph finds its cache full (a
        cache filled inside the graph changes its guards and recompiles it once)."""
        for key in self.stats:
            self._stat(key, dev)

    def _norm(self, key: str, x: Tensor) -> Tensor:
        mean, std = self._stat(key, x.device)
        return (x.float() - mean) / std

    def _unnorm(self, key: str, x: Tensor) -> Tensor:
        mean, std = self._stat(key, x.device)
        return x.float() * std + mean

    @property
    def trajectory_stack(self) -> GemmaStack:
        """The trajectory expert's weights (the action expert's own in ``shared_expert``)."""
        return self.action_expert if self.cfg.variant == "shared_expert" else self.trajectory_expert

    def _stacked_experts(self, dtype: torch.dtype) -> StackedExperts:
        """The experts' weights prepared for the cached denoising step. On CPU that copies every expert
        weight into oneDNN's layout (0.6 GB per pi0 expert in bf16), so it is redone only when a weight
        changed: an optimiser step or a load bumps a tensor's version, a device or dtype move gives new
        storage."""
        stacks = self._stacks()[1:]
        key = (dtype, tuple((w.data_ptr(), w._version) for s in stacks for w in s.parameters()))
        if self._stacked is None or self._stacked[0] != key:
            self._stacked = (key, stack_experts(stacks, dtype))
        return self._stacked[1]

    def _stacks(self) -> list[GemmaStack]:
        if self.cfg.has_trajectory_expert:
            return [self.vlm, self.trajectory_stack, self.action_expert]
        return [self.vlm, self.action_expert]

    def _device(self) -> torch.device:
        return self.embed_tokens.weight.device

    def embed_prefix(self, obs: Mapping) -> tuple[Tensor, Tensor]:
        """Images, environment state, the embodiment token and language -> tokens (B, Lp, W_vlm) and
        validity (B, Lp)."""
        cfg, dev = self.cfg, self._device()
        b = _batch_size(obs)
        embs, valid = [], []
        if cfg.use_images:
            cams = [_camera(obs, cam, b, cfg.vision.image_size, dev) for cam in cfg.cameras]
            images = torch.cat([img for img, _ in cams]).to(self.projector.weight.dtype)  # (n_cam B, 3, S, S)
            with torch.no_grad() if cfg.freeze_vision else contextlib.nullcontext():
                tokens = self.vision(images)  # all cameras in one pass
            for tok, (_, present) in zip(self.projector(tokens).split(b), cams, strict=True):
                embs.append(tok)
                valid.append(present[:, None].expand(b, tok.shape[1]))
        if cfg.environment_state_dim:
            env = _vector(obs, C.ENVIRONMENT_STATE, cfg.environment_state_dim, b, dev)
            env = self._norm(C.ENVIRONMENT_STATE, env).to(self.env_proj.weight.dtype)
            embs.append(self.env_proj(env).view(b, cfg.environment_state_tokens, cfg.vlm.width))
            valid.append(torch.ones(b, cfg.environment_state_tokens, dtype=torch.bool, device=dev))
        if cfg.embodiment_token:  # an observation without has_action (inference) is the robot's
            human = torch.zeros(b, dtype=torch.long, device=dev)
            if C.HAS_ACTION in obs:
                human = (~_get(obs, C.HAS_ACTION, dev).bool().reshape(b)).long()
            embs.append(self.embodiment_embed(human)[:, None])  # (B, 1, W_vlm)
            valid.append(torch.ones(b, 1, dtype=torch.bool, device=dev))
        tokens = self.with_tokens(obs)
        ids, mask = tokens[C.LANGUAGE_TOKENS].to(dev), tokens[C.LANGUAGE_MASK].to(dev)
        if ids.ndim != 2 or ids.shape != mask.shape or ids.shape[0] != b:
            raise InputError(
                f"{C.LANGUAGE_TOKENS!r} {tuple(ids.shape)} and {C.LANGUAGE_MASK!r} {tuple(mask.shape)} "
                f"must both be (B={b}, L)"
            )
        embs.append(self.embed_tokens(ids) * math.sqrt(cfg.vlm.width))
        valid.append(mask.bool())
        return torch.cat(embs, 1), torch.cat(valid, 1)

    def with_tokens(self, obs: Mapping) -> Mapping:
        """``obs`` with its prompts as ids (B, L) long and mask (B, L) bool, L the longest prompt of the
        batch; unchanged if it has them. Training calls this before the compiled loss: prompts are strings,
        and torch.compile would guard on (and recompile for) every arrangement of them in a batch."""
        if C.LANGUAGE_TOKENS in obs or C.LANGUAGE_MASK in obs:
            if C.LANGUAGE_TOKENS not in obs or C.LANGUAGE_MASK not in obs:
                raise InputError(f"{C.LANGUAGE_TOKENS!r} and {C.LANGUAGE_MASK!r} come together")
            return obs
        if C.TASK not in obs:
            raise InputError(f"observation has no {C.TASK!r} (a list of str)")
        task = obs[C.TASK]
        ids, mask = tokenize(
            self.tokenizer, [task] if isinstance(task, str) else list(task), self.cfg.max_token_len
        )
        b = _batch_size(obs)
        if ids.shape[0] != b:
            raise InputError(f"{C.TASK!r} has {ids.shape[0]} strings for a batch of {b}")
        keep = max(int(mask.sum(1).max()), 1)  # drop padding columns no sample uses
        return {**obs, C.LANGUAGE_TOKENS: ids[:, :keep], C.LANGUAGE_MASK: mask[:, :keep]}

    def _states(self, obs: Mapping, has_action: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Normalised, zero-padded robot state (B, max_state_dim) and trajectory state (B, max_traj_dim)."""
        cfg, dev = self.cfg, self._device()
        b = _batch_size(obs)
        traj_state = None
        if cfg.has_trajectory_expert:
            raw = _vector(obs, C.TRAJECTORY_STATE, cfg.trajectory_dim, b, dev)
            traj_state = _pad(self._norm(C.TRAJECTORY_STATE, raw), cfg.max_trajectory_dim)
        state = self._norm(C.STATE, _vector(obs, C.STATE, cfg.state_dim, b, dev))
        if cfg.labels_human_actions and has_action is not None:
            # Human rows have no robot state: their endpoint stands in for the EE position, the rest sits at
            # the robot mean (zero after normalisation).
            raw = _vector(obs, C.TRAJECTORY_STATE, cfg.trajectory_dim, b, dev)
            human = torch.zeros_like(state)
            human[:, : cfg.trajectory_dim] = self._norm(C.STATE, _pad(raw, cfg.state_dim))[
                :, : cfg.trajectory_dim
            ]
            state = torch.where(has_action[:, None], state, human)
        return _pad(state, cfg.max_state_dim), traj_state

    # ----- the network --------------------------------------------------------------------------------

    def _suffix(
        self, state: Tensor, traj_state: Tensor | None, x_act: Tensor, x_traj: Tensor | None, t: Tensor
    ) -> list[Tensor]:
        """Expert blocks: [S'; T] (if any) and [S; A], each (B, 1 + H, W_expert)."""
        dtype = self.action_head.in_proj.weight.dtype
        blocks = []
        if self.cfg.has_trajectory_expert:
            head = self.trajectory_head
            s_traj = head.state_proj(traj_state.to(dtype))[:, None]
            blocks.append(torch.cat([s_traj, head.embed(x_traj.to(dtype), self.trajectory_time(t))], 1))
        head = self.action_head
        blocks.append(
            torch.cat([head.state_proj(state.to(dtype))[:, None], head.embed(x_act.to(dtype), t)], 1)
        )
        return blocks

    def _layout(self, prefix_valid: Tensor) -> tuple[Tensor, Tensor]:
        """Block ids (L,) and validity (B, L) of the full sequence for a given prefix."""
        h, dev = self.cfg.chunk, prefix_valid.device
        ids = [torch.full((prefix_valid.shape[1],), P)]
        if self.cfg.has_trajectory_expert:
            ids += [torch.tensor([S_TRAJ]), torch.full((h,), T)]
        ids += [torch.tensor([S]), torch.full((h,), A)]
        blocks = torch.cat(ids).to(dev)
        suffix_valid = torch.ones(
            prefix_valid.shape[0], blocks.shape[0] - prefix_valid.shape[1], dtype=torch.bool
        )
        return blocks, torch.cat([prefix_valid, suffix_valid.to(dev)], 1)

    def _velocities(self, outs: list[Tensor]) -> tuple[Tensor, Tensor | None]:
        """Expert outputs -> (v_action (B, H, max_action_dim), v_trajectory or None), float32."""
        v_act = self.action_head.out_proj(outs[-1][:, 1:]).float()
        v_traj = (
            self.trajectory_head.out_proj(outs[-2][:, 1:]).float() if self.cfg.has_trajectory_expert else None
        )
        return v_act, v_traj

    def trajectory_time(self, t: Tensor) -> Tensor:
        """(B,) flow time of the trajectory chunk when the action chunk is at ``t`` (B,): ``t`` itself
        unless ``trajectory_time_lead`` lets the plan run ahead (see ModelConfig)."""
        lead = self.cfg.trajectory_time_lead
        if lead == 0:
            return t
        return ((t - lead) / (1 - lead)).clamp(min=self.cfg.time_offset)

    def training_time(self, has_action: Tensor) -> Tensor:
        """(B,) action flow times for a training batch whose rows with actions are ``has_action`` (B,)
        bool; with ``plan_rows_past_lead`` the other rows are moved past the lead (see ModelConfig)."""
        cfg = self.cfg
        t = _sample_time(cfg, has_action.shape[0], has_action.device)
        if not cfg.plan_rows_past_lead:
            return t
        lead = cfg.trajectory_time_lead
        return torch.where(has_action, t, lead + (1 - lead) * t)

    def _trajectory_step(self, t: Tensor, dt: float) -> Tensor | float:
        """The trajectory's Euler step when the actions step by ``dt`` from ``t``: ``dt`` itself, or
        (B, 1, 1) with a lead."""
        if self.cfg.trajectory_time_lead == 0:
            return dt
        return (self.trajectory_time(t + dt) - self.trajectory_time(t))[:, None, None]

    def _drop_prefix(self, b: int, dev: torch.device) -> Tensor | None:
        """The training-time random mask: which samples' S and A rows lose the prefix."""
        p = self.cfg.traj_to_action_mask_prob
        if not (self.training and self.cfg.has_trajectory_expert and p > 0):
            return None
        draw = torch.rand(1 if self.cfg.mask_per_batch else b, device=dev) < p
        return draw.expand(b)

    def velocity(
        self,
        obs: Mapping,
        x_act: Tensor,
        x_traj: Tensor | None,
        t: Tensor,
        drop_prefix: Tensor | None = None,
        has_action: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """One uncached pass over all blocks: predicted velocities (B, H, max_*_dim), float32.

        x_act, x_traj: normalised noisy chunks at flow time t (B,); drop_prefix: (B,) rows whose S and A
        blocks lose P; has_action: (B,) robot rows (read where human rows carry action labels, for their
        states: ``ModelConfig.labels_human_actions``).
        """
        state, traj_state = self._states(obs, has_action)
        prefix, prefix_valid = self.embed_prefix(obs)
        blocks, valid = self._layout(prefix_valid)
        mask = attention_mask(blocks, valid, self.table.to(prefix.device), drop_prefix)
        suffix = self._suffix(state, traj_state, x_act, x_traj, t)
        outs, _ = mot_forward(self._stacks(), [prefix, *suffix], mask, positions(valid))
        return self._velocities(outs)

    # ----- training -----------------------------------------------------------------------------------

    def prepare_training_batch(self, batch: Mapping, split_rows: bool = True) -> Mapping:
        """``batch`` with its prompts tokenized (``with_tokens``) and, for a model with a trajectory expert,
        its rows split into those with actions and those without (``ACTION_ROWS``, ``PLAN_ROWS``). The loss
        then runs the rows without actions through the prefix and the trajectory blocks alone: their S and A
        blocks are never attended by P, S' or T and carry no loss, so dropping them changes no loss and no
        gradient (tested) and saves a third of a human row's tokens. Training calls this before the compiled
        loss (the split is data, the compiled graph sees fixed row counts); ``split_rows=False`` keeps every
        row whole (a compiled loss whose row counts vary would compile a graph for each)."""
        batch = self.with_tokens(batch)
        split = split_rows and self.cfg.has_trajectory_expert and not self.cfg.labels_human_actions
        if not split or ACTION_ROWS in batch:
            return batch
        has_action = _get(batch, C.HAS_ACTION, self._device()).bool().reshape(_batch_size(batch))
        if has_action.all() or not has_action.any():
            # Nothing to drop, or no action rows: then the action noise would be unused and a compiled
            # graph would drop its draw, shifting every later draw away from eager mode's.
            return batch
        return {
            **batch,
            ACTION_ROWS: has_action.nonzero().flatten(),
            PLAN_ROWS: (~has_action).nonzero().flatten(),
        }

    def compute_loss(self, batch: Mapping) -> dict[str, Tensor]:
        """Flow-matching loss over real dims (and, by default, all steps, padded ones holding still); the
        action part only on rows with actions (human rows never train the action expert)."""
        cfg, dev = self.cfg, self._device()
        if not torch.compiler.is_compiling():
            batch = self.prepare_training_batch(batch)
        b = _batch_size(batch)
        has_action = _get(batch, C.HAS_ACTION, dev).bool().reshape(b)
        act, act_valid = self._action_target(batch, has_action, b, dev)  # (B, H, Da), (B, H, Da)

        t = self.training_time(has_action)
        noise_act = torch.randn_like(act)
        x_act = t[:, None, None] * noise_act + (1 - t[:, None, None]) * act
        x_traj = traj = traj_valid = noise_traj = None
        if cfg.has_trajectory_expert:
            traj, traj_valid = self._trajectory_target(batch, b, dev)
            noise_traj = torch.randn_like(traj)
            tau = self.trajectory_time(t)[:, None, None]
            x_traj = tau * noise_traj + (1 - tau) * traj
            if cfg.trajectory_time_lead > 0:  # a plan already clean when the actions are at t <= lead
                traj_valid = traj_valid & (t > cfg.trajectory_time_lead)[:, None, None]

        drop = self._drop_prefix(b, dev)
        if ACTION_ROWS in batch:
            rows, plan_rows = batch[ACTION_ROWS].to(dev), batch[PLAN_ROWS].to(dev)
            v_act, v_traj = self._split_velocity(batch, x_act, x_traj, t, drop, rows, plan_rows)
            act, noise_act, act_valid = act[rows], noise_act[rows], act_valid[rows]
            order = torch.cat([rows, plan_rows])
            traj, noise_traj, traj_valid = traj[order], noise_traj[order], traj_valid[order]
        else:
            v_act, v_traj = self.velocity(batch, x_act, x_traj, t, drop, has_action)
        action_loss = _masked_mse(v_act, noise_act - act, act_valid)
        zero = action_loss.new_zeros(())
        traj_loss = _masked_mse(v_traj, noise_traj - traj, traj_valid) if v_traj is not None else zero
        loss = cfg.trajectory_loss_weight * traj_loss + cfg.action_loss_weight * action_loss
        return {"loss": loss, "trajectory_loss": traj_loss, "action_loss": action_loss}

    def _split_velocity(
        self,
        obs: Mapping,
        x_act: Tensor,
        x_traj: Tensor,
        t: Tensor,
        drop_prefix: Tensor | None,
        action_rows: Tensor,
        plan_rows: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """``velocity`` with the rows without actions run over P, S' and T alone (``prepare_training_batch``;
        ``action_rows`` non-empty). Returns v_action (R, H, max_action_dim) of ``action_rows`` and
        v_trajectory (R + N, H, max_trajectory_dim) of ``action_rows`` then ``plan_rows``, float32."""
        state, traj_state = self._states(obs)
        prefix, prefix_valid = self.embed_prefix(obs)
        blocks, valid = self._layout(prefix_valid)
        table, pos = self.table.to(prefix.device), positions(valid)
        plan_block, act_block = self._suffix(state, traj_state, x_act, x_traj, t)
        r, n = action_rows, plan_rows
        drop = None if drop_prefix is None else drop_prefix[r]
        mask = attention_mask(blocks, valid[r], table, drop)
        outs, _ = mot_forward(self._stacks(), [prefix[r], plan_block[r], act_block[r]], mask, pos[r])
        v_act, v_traj = self._velocities(outs)
        if not n.numel():
            return v_act, v_traj
        lt = prefix.shape[1] + plan_block.shape[1]  # P, S', T
        mask = attention_mask(blocks[:lt], valid[n, :lt], table)
        outs, _ = mot_forward(self._stacks()[:2], [prefix[n], plan_block[n]], mask, pos[n, :lt])
        return v_act, torch.cat([v_traj, self.trajectory_head.out_proj(outs[-1][:, 1:]).float()])

    def _steps(self, batch: Mapping, pad_key: str, b: int, dev) -> Tensor:
        """(B, H) bool: the steps the loss counts; padded ones too unless ``loss_on_padding`` is off."""
        if self.cfg.loss_on_padding:
            return torch.ones(b, self.cfg.chunk, dtype=torch.bool, device=dev)
        return ~_get(batch, pad_key, dev).bool().reshape(b, self.cfg.chunk)

    def _action_target(self, batch: Mapping, has_action: Tensor, b: int, dev) -> tuple[Tensor, Tensor]:
        """Normalised, padded action chunk and its validity per (step, dim).

        ``naive_cotrain`` (and the ``human_action_labels`` study) labels human rows with their trajectory as
        position deltas (``T[k] - T[k-1]``, ``T[-1]`` = the trajectory state) in the action's first three
        dims, normalised with the robot action stats; the other dims of human rows are ignored.
        """
        cfg, h = self.cfg, self.cfg.chunk
        act = _chunk(batch, C.ACTION, h, cfg.action_dim, b, dev)
        step_ok = self._steps(batch, C.ACTION_IS_PAD, b, dev) & has_action[:, None]
        dim_ok = torch.zeros(b, h, cfg.max_action_dim, dtype=torch.bool, device=dev)
        dim_ok[..., : cfg.action_dim] = True
        act = self._norm(C.ACTION, act)
        if cfg.labels_human_actions:
            traj = _chunk(batch, C.TRAJECTORY, h, cfg.trajectory_dim, b, dev)
            start = _vector(batch, C.TRAJECTORY_STATE, cfg.trajectory_dim, b, dev)
            delta = torch.diff(torch.cat([start[:, None], traj], 1), dim=1)  # (B, H, 3)
            human = _pad(delta, cfg.action_dim)
            human = self._norm(C.ACTION, human) * (torch.arange(cfg.action_dim, device=dev) < 3)
            human_rows = ~has_action
            act = torch.where(human_rows[:, None, None], human, act)
            human_ok = self._steps(batch, C.TRAJECTORY_IS_PAD, b, dev) & human_rows[:, None]
            step_ok = step_ok | human_ok
            dim_ok[..., 3 : cfg.action_dim] &= ~human_rows[:, None, None]
        return _pad(act, cfg.max_action_dim), dim_ok & step_ok[..., None]

    def _trajectory_target(self, batch: Mapping, b: int, dev) -> tuple[Tensor, Tensor]:
        cfg, h = self.cfg, self.cfg.chunk
        traj = self.trajectory_in(batch, _chunk(batch, C.TRAJECTORY, h, cfg.trajectory_dim, b, dev))
        step_ok = self._steps(batch, C.TRAJECTORY_IS_PAD, b, dev)
        dim_ok = torch.zeros(b, h, cfg.max_trajectory_dim, dtype=torch.bool, device=dev)
        dim_ok[..., : cfg.trajectory_dim] = True
        return _pad(traj, cfg.max_trajectory_dim), dim_ok & step_ok[..., None]

    # ----- inference ----------------------------------------------------------------------------------

    @torch.no_grad()
    def sample(
        self,
        observation: Mapping,
        noise: Mapping[str, Tensor] | None = None,
        num_steps: int | None = None,
        autocast_dtype: torch.dtype | None = None,
        use_cache: bool = True,
        prefix: ChunkPrefix | None = None,
    ) -> dict[str, Tensor]:
        """Denoise both chunks together in ``num_steps`` Euler steps from t = 1 to 0.

        The prefix runs once and its keys/values are reused (``use_cache=False`` recomputes it every step,
        for testing). ``noise`` ({"action": (B, H, max_action_dim), "trajectory": (B, H, max_traj_dim)})
        makes the result deterministic. ``prefix`` guides both chunks towards the previous chunk
        (real-time chunking, ``model.rtc``). Returns unnormalised ``action`` (B, H, 7) and ``trajectory``
        (B, H, 3); ``baseline`` and ``naive_cotrain`` return no trajectory.
        """
        cfg, dev = self.cfg, self._device()
        steps = num_steps or cfg.num_steps
        if steps < 1:
            raise InputError(f"num_steps must be >= 1, got {steps}")
        ctx = (
            torch.autocast(dev.type, dtype=autocast_dtype)
            if autocast_dtype is not None
            else contextlib.nullcontext()
        )
        with ctx:
            b = _batch_size(observation)
            x_act, x_traj = self._initial_noise(noise, b, dev)
            guide = self._guidance(prefix, observation, b, dev) if prefix is not None else None
            # Guidance's vector-Jacobian products need the differentiable (reference) kernel.
            reference = guide is not None or cfg.denoise_kernel == "reference"
            step = self.velocity if not use_cache else self._cached_velocity(observation, reference)
            dt = -1.0 / steps
            for k in range(steps):
                t = torch.full((b,), 1.0 + k * dt, device=dev)
                if guide is None:
                    v_act, v_traj = step(observation, x_act, x_traj, t)
                else:
                    targets, weights = guide
                    times = [t, self.trajectory_time(t)]
                    v_act, v_traj = guided_velocities(
                        lambda xa, xt, t=t: step(observation, xa, xt, t),
                        [x_act, x_traj],
                        times,
                        targets,
                        weights,
                        prefix.max_guidance,
                    )
                x_act = x_act + dt * v_act
                if x_traj is not None:
                    x_traj = x_traj + self._trajectory_step(t, dt) * v_traj
        out = {"action": self._unnorm(C.ACTION, x_act[..., : cfg.action_dim])}
        if x_traj is not None:
            out["trajectory"] = self.trajectory_out(observation, x_traj[..., : cfg.trajectory_dim])
            out["action"] = self.executed_action(observation, out["action"], out["trajectory"])
        return out

    def trajectory_in(self, observation: Mapping, points: Tensor) -> Tensor:
        """(B, L, 3) world-frame points -> the trajectory tokens' normalised units: mean-std in the world
        frame, or with ``cfg.trajectory_frame == "endpoint"`` the points less the current endpoint (the raw
        ``observation.trajectory_state``) over the trajectory std; ``"endpoint_step"``: those offsets
        mean-std normalised step by step (:meth:`_offset_stats`)."""
        if self.cfg.trajectory_frame == "world":
            return self._norm(C.TRAJECTORY, points)
        start = _vector(observation, C.TRAJECTORY_STATE, 3, points.shape[0], points.device)
        mean, std = self._offset_stats(points.shape[1], points.device)
        return (points.float() - start[:, None] - mean) / std

    def trajectory_out(self, observation: Mapping, x: Tensor) -> Tensor:
        """(B, L, 3) normalised trajectory tokens -> world-frame points (the inverse of :meth:`trajectory_in`)."""
        if self.cfg.trajectory_frame == "world":
            return self._unnorm(C.TRAJECTORY, x)
        start = _vector(observation, C.TRAJECTORY_STATE, 3, x.shape[0], x.device)
        mean, std = self._offset_stats(x.shape[1], x.device)
        return x.float() * std + mean + start[:, None]

    def _offset_stats(self, length: int, dev: torch.device) -> tuple[Tensor, Tensor]:
        """The mean and std that normalise the first ``length`` points' offsets from the endpoint: (3,) zero
        and the trajectory std in the ``endpoint`` frame, (length, 3) each step's own in ``endpoint_step``
        (a real-time chunking prefix covers the chunk's first steps)."""
        if self.cfg.trajectory_frame == "endpoint":
            _, std = self._stat(C.TRAJECTORY, dev)
            return torch.zeros_like(std), std
        mean, std = self._stat(C.TRAJECTORY_OFFSET, dev)
        return mean.view(-1, 3)[:length], std.view(-1, 3)[:length]

    def executed_action(self, observation: Mapping, action: Tensor, trajectory: Tensor) -> Tensor:
        """(B, H, 7) the chunk to execute: ``action`` as sampled, or with ``cfg.plan_positions`` position
        deltas that track the plan's (B, H, 3) points from the current endpoint (the raw
        ``observation.trajectory_state``, the robot's TCP position), each step towards point k limited to
        ``cfg.plan_step_limit_m``: a sampled plan need not start where the robot is, and one long first
        step would be unsafe. Where the plan starts at the endpoint these are its own steps."""
        if not self.cfg.plan_positions:
            return action
        pos = _vector(observation, C.TRAJECTORY_STATE, 3, action.shape[0], action.device).float()
        limit = self.cfg.plan_step_limit_m
        steps = []
        for point in trajectory.float().unbind(1):  # H points, each (B, 3)
            d = point - pos
            d = d * (limit / d.norm(dim=-1, keepdim=True).clamp_min(limit))
            steps.append(d)
            pos = pos + d
        return torch.cat([torch.stack(steps, 1), action[..., 3:]], dim=-1)

    def _guidance(self, prefix: ChunkPrefix, observation: Mapping, b: int, dev) -> tuple[list, list] | None:
        """Normalised, padded targets and (B, H, D) weights for both chunks; None if nothing is guided."""
        cfg, h = self.cfg, self.cfg.chunk
        act = torch.as_tensor(prefix.action, dtype=torch.float32, device=dev)
        if act.ndim != 3 or act.shape[0] != b or act.shape[2] != cfg.action_dim or act.shape[1] > h:
            raise InputError(
                f"prefix action must be (B={b}, L <= {h}, {cfg.action_dim}), got {tuple(act.shape)}"
            )
        overlap = act.shape[1]
        if overlap == 0:
            return None
        w = prefix_weights(h, overlap, prefix.delay).to(dev)[None, :, None]  # (1, H, 1)

        def target(normalised: Tensor, dim: int, max_dim: int) -> tuple[Tensor, Tensor]:
            y = torch.zeros(b, h, max_dim, device=dev)
            y[:, :overlap, :dim] = normalised
            real = torch.zeros(1, 1, max_dim, device=dev)
            real[..., :dim] = 1.0  # padded dims are not guided
            return y, (w * real).expand(b, h, max_dim)

        y_act, w_act = target(self._norm(C.ACTION, act), cfg.action_dim, cfg.max_action_dim)
        targets, weights = [y_act, None], [w_act, None]
        if cfg.has_trajectory_expert and prefix.trajectory is not None:
            traj = torch.as_tensor(prefix.trajectory, dtype=torch.float32, device=dev)
            if tuple(traj.shape) != (b, overlap, cfg.trajectory_dim):
                raise InputError(
                    f"prefix trajectory must be (B={b}, L={overlap}, {cfg.trajectory_dim}), got {tuple(traj.shape)}"
                )
            targets[1], weights[1] = target(
                self.trajectory_in(observation, traj), cfg.trajectory_dim, cfg.max_trajectory_dim
            )
        elif cfg.has_trajectory_expert:  # a plan without its previous points is left free
            targets[1] = torch.zeros(b, h, cfg.max_trajectory_dim, device=dev)
            weights[1] = torch.zeros_like(targets[1])
        return targets, weights

    def _cached_velocity(self, observation: Mapping, reference: bool = False):
        """Run the prefix once; return a ``velocity``-like step over the expert blocks only.

        The step attends the prefix's cached keys/values. ``reference``: through ``mot_forward``, the
        training forward (differentiable: what guidance needs); otherwise the CPU fast kernel, the expert
        blocks (each 1 + H tokens) stacked for norms and residuals with one prepared matmul per projection
        and expert.
        """
        state, traj_state = self._states(observation)
        prefix, prefix_valid = self.embed_prefix(observation)
        blocks, valid = self._layout(prefix_valid)
        mask = attention_mask(blocks, valid, self.table.to(prefix.device))
        pos, lp = positions(valid), prefix.shape[1]
        _, cache = mot_forward([self.vlm], [prefix], mask[:, :lp, :lp], pos[:, :lp], return_cache=True)
        dev = prefix.device
        dtype = torch.get_autocast_dtype(dev.type) if torch.is_autocast_enabled(dev.type) else prefix.dtype
        experts = None if reference else self._stacked_experts(dtype)

        def step(
            _obs: Mapping, x_act: Tensor, x_traj: Tensor | None, t: Tensor
        ) -> tuple[Tensor, Tensor | None]:
            blocks = self._suffix(state, traj_state, x_act, x_traj, t)  # each (B, 1 + H, W)
            if reference:
                out, _ = mot_forward(self._stacks()[1:], blocks, mask[:, lp:], pos[:, lp:], past=cache)
                return self._velocities(out)
            out = stacked_forward(
                experts, self.cfg.expert, torch.stack(blocks), mask[:, lp:], pos[:, lp:], cache
            )
            return self._velocities(list(out))

        return step

    def _initial_noise(self, noise: Mapping[str, Tensor] | None, b: int, dev) -> tuple[Tensor, Tensor | None]:
        cfg, h = self.cfg, self.cfg.chunk
        shapes = {"action": (b, h, cfg.max_action_dim)}
        if cfg.has_trajectory_expert:
            shapes["trajectory"] = (b, h, cfg.max_trajectory_dim)
        out = {}
        for key, shape in shapes.items():
            if noise is None:
                out[key] = torch.randn(shape, device=dev)
                continue
            if key not in noise:
                raise InputError(f"noise has no {key!r}; expected keys {sorted(shapes)}")
            if tuple(noise[key].shape) != shape:
                raise InputError(f"noise[{key!r}] has shape {tuple(noise[key].shape)}, expected {shape}")
            out[key] = noise[key].to(dev, torch.float32)
        if "trajectory" in out and cfg.trajectory_noise_scale != 1.0:
            out["trajectory"] = out["trajectory"] * cfg.trajectory_noise_scale
        return out["action"], out.get("trajectory")


def build_policy(cfg: ModelConfig, stats: Mapping[str, Mapping[str, list[float]]]) -> Traj2ActionPolicy:
    """The policy for ``cfg`` with freshly initialised weights and ``stats`` for normalisation."""
    return Traj2ActionPolicy(cfg, stats)


def init_weights(module: nn.Module) -> None:
    """GPT-style init (normal 0.02, zero bias); norms at identity (Gemma RMSNorm weights are offsets)."""
    for m in module.modules():
        if isinstance(m, nn.Linear | nn.Conv2d | nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, RMSNorm):
            nn.init.zeros_(m.weight)


# ----- helpers ------------------------------------------------------------------------------------------


def required_stats(cfg: ModelConfig) -> dict[str, int]:
    """Stats keys this config normalises with, and their lengths."""
    need = {C.STATE: cfg.state_dim, C.ACTION: cfg.action_dim}
    if cfg.has_trajectory_expert:
        need[C.TRAJECTORY_STATE] = cfg.trajectory_dim
        need[C.TRAJECTORY] = cfg.trajectory_dim
        if cfg.trajectory_frame == "endpoint_step":
            need[C.TRAJECTORY_OFFSET] = cfg.chunk * cfg.trajectory_dim
    if cfg.environment_state_dim:
        need[C.ENVIRONMENT_STATE] = cfg.environment_state_dim
    return need


def _check_stats(cfg: ModelConfig, stats: Mapping) -> dict[str, dict[str, list[float]]]:
    out = {}
    for key, n in required_stats(cfg).items():
        if key not in stats:
            raise InputError(f"stats have no {key!r} (have {sorted(stats)})")
        entry = {}
        for field in ("mean", "std"):
            if field not in stats[key]:
                raise InputError(f"stats[{key!r}] has no {field!r}")
            values = [float(v) for v in torch.as_tensor(stats[key][field], dtype=torch.float64).flatten()]
            if len(values) != n:
                hint = " (set environment_state_dim)" if key == C.ENVIRONMENT_STATE else ""
                raise InputError(f"stats[{key!r}][{field!r}] has {len(values)} values, expected {n}{hint}")
            if not all(math.isfinite(v) for v in values):
                raise InputError(f"stats[{key!r}][{field!r}] is not finite")
            entry[field] = values
        out[key] = entry
    return out


def _batch_size(obs: Mapping) -> int:
    for key in (C.STATE, C.TRAJECTORY_STATE, C.ENVIRONMENT_STATE):
        if key in obs:
            return int(torch.as_tensor(obs[key]).shape[0])
    raise InputError(f"observation has none of {C.STATE!r}, {C.TRAJECTORY_STATE!r}, {C.ENVIRONMENT_STATE!r}")


def _get(obs: Mapping, key: str, dev) -> Tensor:
    if key not in obs:
        raise InputError(f"batch has no {key!r}")
    return torch.as_tensor(obs[key]).to(dev)


def _finite(x: Tensor, key: str) -> Tensor:
    """``x``, checked finite. Skipped inside torch.compile, where the data-dependent branch would break the
    graph at every input: the compiled training loss checks its batch before the graph (trainer)."""
    if torch.compiler.is_compiling():
        return x
    if x.is_floating_point() and not torch.isfinite(x).all():
        raise InputError(f"{key!r} contains NaN or inf")
    return x


def _vector(obs: Mapping, key: str, dim: int, b: int, dev) -> Tensor:
    x = _get(obs, key, dev).float()
    if tuple(x.shape) != (b, dim):
        raise InputError(f"{key!r} has shape {tuple(x.shape)}, expected ({b}, {dim})")
    return _finite(x, key)


def _chunk(obs: Mapping, key: str, h: int, dim: int, b: int, dev) -> Tensor:
    x = _get(obs, key, dev).float()
    if tuple(x.shape) != (b, h, dim):
        raise InputError(f"{key!r} has shape {tuple(x.shape)}, expected ({b}, {h}, {dim})")
    return _finite(x, key)


def _camera(obs: Mapping, cam: str, b: int, size: int, dev) -> tuple[Tensor, Tensor]:
    """Image (B, 3, S, S) and presence (B,). An absent camera key is an all -1 image with its mask off."""
    key, mkey = C.IMAGE_PREFIX + cam, C.IMAGE_MASK_PREFIX + cam
    if key not in obs:
        return torch.full((b, 3, size, size), -1.0, device=dev), torch.zeros(b, dtype=torch.bool, device=dev)
    img = _get(obs, key, dev)
    if img.dtype == torch.uint8:
        raise InputError(f"{key!r} is uint8; the policy takes float images in [-1, 1] (prepare_observation)")
    if tuple(img.shape) != (b, 3, size, size):
        raise InputError(f"{key!r} has shape {tuple(img.shape)}, expected ({b}, 3, {size}, {size})")
    _finite(img.float(), key)
    present = (
        _get(obs, mkey, dev).bool().reshape(b) if mkey in obs else torch.ones(b, dtype=torch.bool, device=dev)
    )
    return img.float(), present


def _pad(x: Tensor, dim: int) -> Tensor:
    """Zero-pad the last dimension to ``dim``."""
    return F.pad(x, (0, dim - x.shape[-1]))


def _sample_time(cfg: ModelConfig, b: int, dev) -> Tensor:
    beta = torch.distributions.Beta(torch.tensor(cfg.time_beta_alpha), torch.tensor(cfg.time_beta_beta))
    return (beta.sample((b,)) * cfg.time_scale + cfg.time_offset).to(dev)


def _masked_mse(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Mean squared error over the True entries of ``valid``; 0 (with a graph) when there are none."""
    err = (pred - target.float()).pow(2) * valid
    return err.sum() / valid.sum().clamp(min=1)
