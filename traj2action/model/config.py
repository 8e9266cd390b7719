"""Model configs and the named presets (docs/model.md).

A preset fixes the architecture; ``traj2action.config.override`` changes fields (``variant=baseline``,
``traj_to_action_mask_prob=0``) without copying code. Every shape the weights depend on lives here, so a
checkpoint's ``config.json`` is enough to rebuild the network.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

from traj2action import constants as C
from traj2action.config import ConfigError, Registry, frozen

Variant = C.Variant
VARIANTS: tuple[str, ...] = C.VARIANTS
TRAJECTORY_FRAMES = ("world", "endpoint", "endpoint_step")  # ModelConfig.trajectory_frame


@frozen
class GemmaConfig:
    """One Gemma-style decoder stack (the VLM or an expert). All stacks of a model share the head layout."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256
    # "tanh" is Gemma's GELU; "none" (exact GELU) is ~4x cheaper on CPU, for stacks trained from scratch.
    gelu_approximate: Literal["tanh", "none"] = "tanh"


@frozen
class VisionConfig:
    """A SigLIP-style ViT: patch conv, learned position embedding, pre-norm blocks, final LayerNorm."""

    image_size: int = 224
    patch_size: int = 14
    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16
    gelu_approximate: Literal["tanh", "none"] = "tanh"

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@frozen
class ModelConfig:
    """The whole policy: which variant, which prefix inputs, which stacks, which training masks."""

    variant: Variant = "traj2action"
    vision: VisionConfig = VisionConfig()
    vlm: GemmaConfig = GemmaConfig(width=2048, depth=18, mlp_dim=16384)
    expert: GemmaConfig = GemmaConfig(width=1024, depth=18, mlp_dim=4096)
    # Prefix inputs: camera images (SigLIP tokens), language tokens, optional environment-state tokens.
    cameras: tuple[str, ...] = C.CAMERAS
    use_images: bool = True
    environment_state_dim: int = 0  # 0: no environment-state tokens
    environment_state_tokens: int = 4
    # One more prefix token saying whose demonstration a row is (robot or human; inference is the robot's).
    # Images show the embodiment; a state preset's prefix does not, so without it a trajectory expert
    # trained on both plans the same path for both, and where a hand and a gripper take hold differently
    # (sim.tasks.Pick.human_grasp) the robot is handed the hand's plan. Every variant reads it alike.
    embodiment_token: bool = False
    # Language: "paligemma" reads tokenizer.json from tokenizer_path; "words" (hashed words, vocab_size ids)
    # and "bytes" (UTF-8) are built in, for models trained from scratch (model/tokenizer.py).
    tokenizer: Literal["paligemma", "words", "bytes"] = "paligemma"
    tokenizer_path: str | None = None
    vocab_size: int = 257152
    max_token_len: int = 48
    # Chunks and padded dims.
    chunk: int = C.CHUNK
    state_dim: int = C.STATE_DIM
    action_dim: int = C.ACTION_DIM
    trajectory_dim: int = C.TRAJECTORY_DIM
    max_state_dim: int = C.MAX_DIM
    max_action_dim: int = C.MAX_DIM
    max_trajectory_dim: int = C.MAX_DIM
    # Flow matching.
    num_steps: int = 10
    # The kernel of the cached denoising step (the prefix runs once, its keys/values are reused): "stacked"
    # runs the expert blocks stacked with prepared oneDNN weights (the CPU fast path, model.backbone);
    # "reference" is the training forward itself (mot_forward with the cached prefix). Same results (tested).
    denoise_kernel: Literal["stacked", "reference"] = "stacked"
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_scale: float = 0.999
    time_offset: float = 0.001
    min_period: float = 4e-3
    max_period: float = 4.0
    # Training masks. The public implementation draws the random mask once per batch and lets the action
    # side (S and A) attend the trajectory-state token; all off by default (docs/model.md).
    traj_to_action_mask_prob: float = 0.2
    mask_per_batch: bool = False
    robot_state_attends_trajectory_state: bool = False
    action_attends_trajectory_state: bool = False
    # Control, on by default: off, S and A never attend the trajectory tokens, so the trajectory expert still
    # shares the VLM and trains it through its loss but hands the action expert no plan. traj2action with
    # it on minus with it off is what the plan itself adds (docs/results.md, twentieth session).
    action_attends_trajectory: bool = True
    # Study, on by default: off, S and A never attend the prefix, in training and at sampling alike (a
    # traj_to_action_mask_prob near 1 is not this: that mask is training-only), so every scene fact reaches
    # the actions through the trajectory tokens: their plan, and their hidden states, which read the prefix.
    action_attends_prefix: bool = True
    # Loss. L = trajectory_loss_weight * L_traj + action_loss_weight * L_action (the public code's 32-dim
    # padded mean comes to about 3:7). Padded steps (a chunk past the episode end, holding still) are
    # supervised unless loss_on_padding is off: the action expert sees the plan's padded points in training
    # and must see learned ones at sampling (docs/data.md, episode ends).
    # Flow time of the trajectory chunk: the paper denoises both chunks with one t (0). With a lead l > 0
    # the plan runs ahead: at action time t it is at max((t - l) / (1 - l), time_offset), clean once the
    # actions reach t = l (a departure from the paper, for studying whether the actions follow the plan).
    trajectory_time_lead: float = 0.0
    # With a lead, rows without actions (human rows) would lose a third of their draws: at t <= lead their
    # plan is clean and trains nothing (P(t <= 0.5) = 0.35 under Beta(1.5, 1)). On, those rows draw their
    # action time past the lead, so their trajectory time follows the time distribution itself; action
    # rows keep the joint times sampling visits. Off by default, so recorded lead runs reproduce.
    plan_rows_past_lead: bool = False
    # The frame of the trajectory tokens: "world" (the paper: absolute points, mean-std normalised) or, a
    # study, "endpoint" (the points less the current endpoint, over the trajectory std): the frame the state
    # presets' environment state is in, so a plan need not add the absolute position to reach a target.
    # "endpoint_step", a study: the same offsets, each chunk step k mean-std normalised by the offsets' own
    # statistics at step k (pooled over human and robot frames, ``trajectory_offset`` in the checkpoint's
    # stats): under the trajectory std the first points, the ones evaluation executes, span a tenth of the
    # unit noise the flow starts from; here every step spans one, as each action delta does.
    # Samples are world-frame either way.
    trajectory_frame: str = "world"
    # Study, off by default: human rows also train the action expert, labelled as naive_cotrain labels them
    # (their trajectory's position deltas). The paper (and the public code's intent) trains the action
    # expert on robot rows alone; with this on, traj2action minus naive_cotrain measures what the plan adds
    # on top of the human action labels, and naive_cotrain minus it what those labels add.
    human_action_labels: bool = False
    # Study, off by default: the action chunk's position deltas track the sampled plan's points from the
    # current endpoint (at most plan_step_limit_m a step; the robot operator moves <= 2.8 cm per 0.1 s),
    # the action expert giving rotation and gripper. A robot row's trajectory is its TCP path at the action
    # rate, so its recorded deltas are exactly the plan's steps; this executes the plan by construction
    # where an action expert trained on few robot demos does not follow one (docs/results.md, thirteenth
    # session). Inference only: training is unchanged.
    plan_positions: bool = False
    plan_step_limit_m: float = 0.03
    # Inference only: the plan's initial noise is this times a standard normal draw (an explicit ``noise``
    # too). 1 samples the learned distribution; below 1 samples nearer its likeliest path (0: the flow's
    # path from the mean noise), for a plan that guides actions rather than one path among many. Training
    # is unchanged.
    trajectory_noise_scale: float = 1.0
    trajectory_loss_weight: float = 1.0
    action_loss_weight: float = 1.0
    loss_on_padding: bool = True
    # The rate (Hz) the action chunk executes at: the robot trajectory's fps it was trained on (the trainer
    # sets it from data.robot_trajectory_fps); evaluation, ``run`` and ``serve`` execute at this rate.
    control_hz: float = 10.0
    freeze_vision: bool = False

    # What each variant is, in one place (everything else asks these, not the variant's name).
    @property
    def has_trajectory_expert(self) -> bool:
        """Plans a trajectory chunk (traj2action, shared_expert); its replies carry ``trajectory``."""
        return self.variant in ("traj2action", "shared_expert")

    @property
    def labels_human_actions(self) -> bool:
        """Human rows carry action labels (their trajectory's position deltas) for the action expert."""
        return self.variant == "naive_cotrain" or self.human_action_labels

    @property
    def learns_from_human_data(self) -> bool:
        """Trains on human rows: every variant but the baseline (pi0), which has nothing to learn from them."""
        return self.variant != "baseline"

    def validate(self) -> ModelConfig:
        """Fail early, naming the field, on shapes the network cannot be built with."""
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant {self.variant!r} is not one of {VARIANTS}")
        sizes = [
            *(f"{stack}.{f}" for stack in ("vlm", "expert") for f in ("width", "depth", "mlp_dim", "num_heads")),
            *(f"{stack}.{f}" for stack in ("vlm", "expert") for f in ("num_kv_heads", "head_dim")),
            *(f"vision.{f}" for f in ("image_size", "patch_size", "width", "depth", "mlp_dim", "num_heads")),
            "vocab_size", "max_token_len", "chunk", "num_steps", "environment_state_tokens",
            "state_dim", "action_dim", "trajectory_dim",
        ]  # fmt: skip
        for name in sizes:
            value = self
            for part in name.split("."):
                value = getattr(value, part)
            if value < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")
        if self.environment_state_dim < 0:
            raise ConfigError(f"environment_state_dim must be >= 0, got {self.environment_state_dim}")
        for name in ("num_heads", "num_kv_heads", "head_dim"):
            if getattr(self.vlm, name) != getattr(self.expert, name):
                raise ConfigError(f"vlm.{name} and expert.{name} must match (one attention over all blocks)")
        if self.vlm.num_heads % self.vlm.num_kv_heads:
            raise ConfigError("vlm.num_heads must be a multiple of vlm.num_kv_heads")
        if self.use_images and (not self.cameras or self.vision.image_size % self.vision.patch_size):
            raise ConfigError("use_images needs cameras and vision.image_size divisible by vision.patch_size")
        if self.vision.width % self.vision.num_heads:
            raise ConfigError("vision.width must be a multiple of vision.num_heads")
        if not self.use_images and self.environment_state_dim <= 0:
            raise ConfigError("a model without images needs environment_state_dim > 0")
        for dim, max_dim in (("state_dim", "max_state_dim"), ("action_dim", "max_action_dim")):
            if getattr(self, dim) > getattr(self, max_dim):
                raise ConfigError(f"{dim} exceeds {max_dim}")
        if self.trajectory_dim > self.max_trajectory_dim:
            raise ConfigError("trajectory_dim exceeds max_trajectory_dim")
        if not 0.0 <= self.traj_to_action_mask_prob <= 1.0:
            raise ConfigError("traj_to_action_mask_prob must be in [0, 1]")
        if self.traj_to_action_mask_prob == 1.0 and self.action_attends_prefix:
            raise ConfigError(
                "traj_to_action_mask_prob=1 drops the prefix from every training row but never at "
                "sampling, so the action expert would first see the prefix when it acts; for an action "
                "side that never reads the prefix set action_attends_prefix=false"
            )
        if self.human_action_labels and not self.learns_from_human_data:
            raise ConfigError(
                f"human_action_labels needs a variant that trains on human rows, not {self.variant!r}"
            )
        if not 0.0 < self.plan_step_limit_m < float("inf"):
            raise ConfigError(f"plan_step_limit_m must be finite and > 0, got {self.plan_step_limit_m}")
        if not 0.0 <= self.trajectory_noise_scale < float("inf"):
            raise ConfigError(
                f"trajectory_noise_scale must be finite and >= 0, got {self.trajectory_noise_scale}"
            )
        if self.plan_positions and not self.has_trajectory_expert:
            raise ConfigError(
                f"plan_positions needs a trajectory expert's plan; variant {self.variant!r} has none"
            )
        for name in ("action_attends_trajectory", "action_attends_prefix"):
            if not getattr(self, name) and not self.has_trajectory_expert:
                raise ConfigError(
                    f"{name}=false needs a trajectory expert; variant {self.variant!r} has none"
                )
        if not (self.action_attends_trajectory or self.action_attends_prefix):
            raise ConfigError("action_attends_trajectory and action_attends_prefix cannot both be false")
        if self.trajectory_frame not in TRAJECTORY_FRAMES:
            raise ConfigError(
                f"trajectory_frame must be one of {TRAJECTORY_FRAMES}, got {self.trajectory_frame!r}"
            )
        if not 0.0 <= self.trajectory_time_lead < 1.0:
            raise ConfigError(f"trajectory_time_lead must be in [0, 1), got {self.trajectory_time_lead}")
        if self.plan_rows_past_lead and self.trajectory_time_lead == 0:
            raise ConfigError(
                "plan_rows_past_lead needs trajectory_time_lead > 0 (without a lead it changes nothing)"
            )
        for name in ("trajectory_loss_weight", "action_loss_weight"):
            w = getattr(self, name)
            if not 0.0 <= w < float("inf"):
                raise ConfigError(f"{name} must be finite and >= 0, got {w}")
        if not 0.0 < self.control_hz < float("inf"):
            raise ConfigError(f"control_hz must be finite and > 0, got {self.control_hz}")
        if self.tokenizer == "paligemma" and self.tokenizer_path is None:
            raise ConfigError(
                "tokenizer=paligemma needs tokenizer_path (a local directory with tokenizer.json)"
            )
        if self.tokenizer == "bytes" and self.vocab_size < 258:
            raise ConfigError(f"tokenizer=bytes needs vocab_size >= 258 (its ids), got {self.vocab_size}")
        if self.tokenizer == "words" and not 3 < self.vocab_size <= 1 << 20:
            raise ConfigError(f"tokenizer=words needs 3 < vocab_size <= 2**20, got {self.vocab_size}")
        return self


MODEL_PRESETS: Registry = Registry("model")

# PaliGemma 2B (SigLIP So400m/14 at 224 px + Gemma 2B) and Gemma-300M-class experts: the pi0 shapes.
# tokenizer_path must be set to a local PaliGemma tokenizer directory (override tokenizer_path=DIR).
MODEL_PRESETS.register("pi0", ModelConfig())

# Trains from scratch on CPU in the simulation: 96 px images, 16 px patches (36 tokens a camera), one
# token a word (1,024 hashed ids: the tasks' 20 words share none; a colour word is one embedding to ground,
# and a prompt is 7-13 tokens, where UTF-8 bytes made it 26-50). Sized in docs/model.md; the patch size and
# tokenizer were chosen for training speed on this CPU with the same losses (docs/training.md).
_SMALL = ModelConfig(
    vision=VisionConfig(
        image_size=96, patch_size=16, width=192, depth=4, mlp_dim=768, num_heads=4, gelu_approximate="none"
    ),
    vlm=GemmaConfig(width=256, depth=4, mlp_dim=1024, num_heads=4, head_dim=64, gelu_approximate="none"),
    expert=GemmaConfig(width=128, depth=4, mlp_dim=512, num_heads=4, head_dim=64, gelu_approximate="none"),
    tokenizer="words",
    vocab_size=1024,
    max_token_len=16,
)
MODEL_PRESETS.register("small", _SMALL)

# Same backbone, no images: environment-state tokens + language in the prefix, for fast CPU experiments.
MODEL_PRESETS.register("small-state", replace(_SMALL, use_images=False, environment_state_dim=32))

# For tests: seconds on CPU.
MODEL_PRESETS.register(
    "tiny",
    ModelConfig(
        vision=VisionConfig(image_size=32, patch_size=8, width=32, depth=1, mlp_dim=64, num_heads=2),
        vlm=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16),
        expert=GemmaConfig(width=16, depth=2, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=16),
        tokenizer="bytes",
        vocab_size=258,
        max_token_len=16,
        chunk=8,
        max_state_dim=12,
        max_action_dim=10,
        max_trajectory_dim=6,
        num_steps=4,
        environment_state_dim=6,
        environment_state_tokens=2,
    ),
)
