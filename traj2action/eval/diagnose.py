"""Does a trained policy's action expert follow its own trajectory plan? Offline figures on held-out samples.

Three groups of figures, computed on a fixed, seeded subset of frames of the datasets given (use episodes
the checkpoint was **not** trained on: on training episodes every figure looks better than it is):

``teacher_forcing`` (robot frames)
    The action chunk sampled in ``num_steps`` Euler steps while the trajectory tokens are (``plan``) the
    policy's own, denoised together with the actions (plain ``policy.sample``); (``ground_truth``) the
    ground-truth future trajectory, noised to the current flow time ``t * noise + (1 - t) * T`` at every
    step (what the action expert saw in training); (``noise``) pure noise at every step. Each with the
    prefix (images, environment state, language) visible to the action expert and with it dropped
    (``prefix_dropped``: the mode the random prefix mask trains). Errors against the dataset's action
    chunk: ``action_mse`` (normalised units, over the 7 action dims and all H steps), ``ee_path_error_cm``
    and ``ee_final_error_cm`` (the summed position deltas of the chunk against the ground truth's, mean
    over steps / at the last step). A policy that uses its plan does worse with ``noise`` than with
    ``plan``; one whose ``ground_truth`` error is far below ``plan`` is limited by its planner.
    ``by_phase`` splits the prefix-kept figures by what the dataset's own chunk does with the gripper
    (``PHASES``): ``grasp`` (it closes within ``grasp_window_s``: the last moments before the grasp, where
    the gripper must be placed to the centimetre), ``hold`` (closed at its first step) and ``approach``
    (every other frame). A chunk (50 steps at 10 Hz) outlasts a PWB approach, so the window is shorter.
``plan_quality`` (robot and human frames, separately)
    The sampled plan against the ground-truth trajectory over its non-padded steps: ``ade_cm`` (mean
    distance), ``fde_cm`` (at the last non-padded step), ``start_cm`` (the first point against where the
    robot is), ``offset_cm`` and ``shape_cm`` (the plan's mean offset from the truth, and the distance left
    once it is removed: a plan of the right shape in the wrong place, or the reverse; ``offset_{x,y,z}_cm``
    say which way, signed and averaged over frames, so a bias shows where the norm averages a spread), and
    ``plan_jitter_cm`` vs ``ground_truth_jitter_cm`` (mean norm of the second difference of the points: a
    jagged random walk shows as a jitter far above the ground truth's). ``executed_ade_cm`` and
    ``executed_horizontal_cm`` score only the points the evaluation executes (``feedback_horizon_s``, 1 s
    of each chunk), in all three axes and in the world's horizontal plane: over a 5 s chunk the ADE is
    mostly when the arm gets somewhere (a state policy's plan, which never topples PWB's bottle, is as far
    off as an image policy's), where the executed horizontal error is where the gripper comes down. ``plan_action_agreement`` compares, on robot frames,
    the end-effector path the sampled actions imply (trajectory state + summed position deltas; action k
    ends at trajectory point k, docs/data.md, the one clock) with the sampled plan, and the same for the dataset's
    actions and trajectory as the floor the data allow.
``plan_sensitivity`` (robot frames)
    At fixed flow times (0.9, 0.5, 0.2) with one fixed noise shared by every sample, the rms change of the
    predicted action velocity when each sample's trajectory tokens are swapped with another sample's
    (the batch rolled by one), against the change when the observation (environment state and/or images)
    is swapped the same way, and the velocity error against the target ``noise - action`` with and
    without each swap. The action expert follows its plan when ``ratio`` (trajectory / observation) is a
    sizeable fraction of one; ``summary.follows_plan`` reads it at t = 0.5 against ``FOLLOWS_PLAN_RATIO``.

``environment_state_sensitivity`` (robot frames, models that read an environment state; every variant)
    At the flow time nearest 0.5, the rms change of the action velocity (and of the trajectory velocity)
    when one body's position or orientation in the environment state is swapped with another sample's,
    and its ``share`` of the change when the whole environment state is swapped. A shortcut shows as a
    large share for a part that should not matter: PTT's policies from 20 demos read the tomato's random
    turn as a key to their training layouts (docs/results.md, fifteenth session). Bodies are named by the
    checkpoint's task (``Task.bodies``) when it was trained on one.
``endpoint_feedback`` (robot frames with the gripper open, models that read an environment state)
    Does the policy close the loop? The endpoint is moved ``feedback_shift_m`` sideways, in the robot state
    and in every body's position relative to it alike (the scene stays, the arm is displaced), in four
    horizontal directions, and the chunk is sampled again with the same noise: ``gain`` is the share of the
    displacement its first ``feedback_horizon_s`` of actions take back (1: it heads back to where it was
    going; 0: it replays the same motion from the displaced start, open loop), by phase (``approach``,
    ``grasp``). A policy with a low gain cannot correct its own drift: SRP's baseline from 30 demos takes
    back 21% in a second of approach and nothing in the last 0.5 s before the grasp, where a 9 mm ring
    tube needs the centimetre (docs/results.md, sixteenth session).

Variants without a trajectory expert (``baseline``, ``naive_cotrain``) get the action error of plain
sampling and the environment-state figures; every other figure is null, and ``null_reasons`` (keyed by
the figure's dotted path) says why.

``closed_loop`` (optional, :func:`closed_loop`): success in the simulation with the policy's own plan
(``plan``) and with pure-noise trajectory tokens (``noise``), through the evaluation's control loop and
``ModelPolicy`` (:class:`traj2action.eval.plans.NoisePlanPolicy` is the wrapper). For the robot operator's
own plan in closed loop, see ``traj2action eval --plan oracle`` (:mod:`traj2action.eval.plans`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset as TorchDataset
from torch.utils.data import default_collate

from traj2action import constants as C
from traj2action.config import frozen
from traj2action.eval.plans import NO_EXPERT, TRAJECTORY_MODES, NoisePlanPolicy, sample_with_trajectory

REPORT = "diagnose.json"
PLOT = "diagnose.png"
PREFIX_MODES = ("prefix_kept", "prefix_dropped")
PHASES = ("approach", "grasp", "hold")
# summary.follows_plan: a trajectory swap moves the action velocity by at least this fraction of what an
# observation swap does (at t = 0.5, prefix kept). A reading aid, not a law: look at the figures.
FOLLOWS_PLAN_RATIO = 0.25

UNITS = {
    "action_mse": "normalised action units squared, mean over the 7 action dims and all H steps",
    "ee_path_error_cm": "cm, |sum of predicted position deltas - sum of true ones| averaged over the H steps",
    "ee_final_error_cm": "cm, the same at the last step of the chunk",
    "ade_cm": "cm, mean distance of plan and ground-truth points over non-padded steps",
    "fde_cm": "cm, distance at the last non-padded step",
    "start_cm": "cm, distance of the plan's first point and the ground truth's (where the robot is)",
    "offset_cm": "cm, norm of the plan's mean offset from the ground truth over non-padded steps",
    "shape_cm": "cm, ade_cm once that mean offset is taken off the plan",
    "offset_xyz_cm": "cm, that mean offset's world x / y / z, signed (plan minus ground truth)",
    "executed_ade_cm": "cm, ade_cm over the steps evaluation executes (feedback_horizon_s of the chunk)",
    "executed_horizontal_cm": "cm, the same in the world's horizontal plane (x, y)",
    "jitter_cm": "cm, mean norm of the second difference of consecutive points (non-padded)",
    "agreement_cm": "cm, distance of start + summed action position deltas and the trajectory, per point",
    "velocity_rms": "normalised units per unit flow time, rms over samples, the 7 action dims, H steps",
    "velocity_mse": "normalised units squared, |predicted - (noise - action)|^2 mean over 7 dims, H steps",
    "gain": "share of the endpoint's displacement the first feedback_horizon_s of actions take back",
}
FEEDBACK_PHASES = PHASES[:2]  # gripper open: a held body's relative position cannot move with the arm


@frozen
class DiagnoseConfig:
    samples: int = 256  # frames per embodiment, drawn without replacement with ``seed``
    batch_size: int = 64
    seed: int = 0
    episodes: int | None = None  # use only the first N episodes of each dataset (None: all)
    times: tuple[float, ...] = (0.9, 0.5, 0.2)  # flow times of plan_sensitivity
    num_steps: int | None = None  # Euler steps; None: the checkpoint's
    autocast: Literal["none", "bf16"] = "none"
    plot_samples: int = 3  # samples per embodiment kept for the plot
    grasp_window_s: float = 0.5  # by_phase: a frame is in ``grasp`` when its chunk closes within this
    feedback_shift_m: float = 0.03  # endpoint_feedback: how far the endpoint is displaced
    # endpoint_feedback: the seconds of actions counted (the evaluation executes 1 s of each chunk)
    feedback_horizon_s: float = 1.0


# ----- data ---------------------------------------------------------------------------------------------


def loader_config(model_cfg: Any, data_cfg: Any | None = None):
    """The LoaderConfig a checkpoint was trained with: shapes from its model, fps from its data config."""
    from traj2action.train.config import DataConfig, TrainConfig
    from traj2action.train.data import loader_config as train_loader_config

    return train_loader_config(TrainConfig(model=model_cfg, data=data_cfg or DataConfig()))


def open_dataset(path: str | Path):
    """A traj2action dataset on disk, or a ValueError that says what the folder is not."""
    from traj2action.data import Dataset, DatasetError

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such dataset folder")
    try:
        ds = Dataset(path, cache_mb=64)
    except (DatasetError, OSError, KeyError) as e:
        raise ValueError(
            f"{path} is not a traj2action dataset (a LeRobot v3.0/v2.1 folder with meta/info.json): {e}"
        ) from e
    where = path / "meta/info.json"
    if ds.embodiment not in C.EMBODIMENTS:
        raise ValueError(f"{where}: embodiment {ds.embodiment!r} is not one of {C.EMBODIMENTS}")
    if C.TRAJECTORY_STATE not in ds.features:
        raise ValueError(
            f"{where}: feature {C.TRAJECTORY_STATE!r} is missing, so this is not a traj2action dataset "
            "(no endpoint trajectory to compare plans with)"
        )
    if ds.num_frames == 0:
        raise ValueError(f"{path}: the dataset is empty (no episodes)")
    return ds


def check_datasets(model_cfg: Any, datasets: Sequence) -> None:
    """Everything about the datasets that would make the policy's input wrong, as one clear error."""
    from traj2action.train.data import check_dataset

    for ds in datasets:
        check_dataset(model_cfg, ds, ds.embodiment)
    if not model_cfg.has_trajectory_expert and not any(ds.embodiment == "robot" for ds in datasets):
        raise ValueError(
            f"variant {model_cfg.variant!r} has no trajectory expert, so only robot datasets can be "
            "diagnosed (action errors); give a robot dataset with --data"
        )


def open_samples(paths: Sequence[str | Path], model_cfg: Any, data_cfg: Any | None = None):
    """The held-out sample dataset (``TrajectoryDataset``) of ``paths`` in the model's input form."""
    from traj2action.data.loader import TrajectoryDataset

    if not paths:
        raise ValueError("no dataset given (--data DIR)")
    datasets = [open_dataset(p) for p in paths]
    check_datasets(model_cfg, datasets)
    return TrajectoryDataset(datasets, loader_config(model_cfg, data_cfg))


def select_indices(samples: TorchDataset, cfg: DiagnoseConfig) -> dict[str, np.ndarray]:
    """Seeded, fixed subsets of at most ``cfg.samples`` robot and human frames (in draw order).

    A ``TrajectoryDataset`` says which frames are human (``is_human``) and, with ``cfg.episodes``, which
    belong to the first N episodes of each dataset; any other torch Dataset is read once for
    ``has_action``.
    """
    if cfg.samples < 1 or cfg.batch_size < 1:
        raise ValueError(f"samples and batch_size must be >= 1, got {cfg.samples} and {cfg.batch_size}")
    if hasattr(samples, "is_human"):
        human = np.asarray(samples.is_human, bool)
    else:
        human = np.array([not bool(samples[i][C.HAS_ACTION]) for i in range(len(samples))], bool)
    allowed = np.ones(len(human), bool)
    if cfg.episodes is not None:
        if cfg.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
        if not hasattr(samples, "datasets"):
            raise ValueError("episodes= needs a TrajectoryDataset (it reads the episode bounds)")
        parts = []
        for ds in samples.datasets:
            ends = ds.episode_bounds()[:, 1]
            episode = np.searchsorted(ends, np.arange(ds.num_frames), side="right")
            parts.append(episode < cfg.episodes)
        allowed = np.concatenate(parts)
    rng = np.random.default_rng(cfg.seed)
    out = {}
    for name, rows in (("robot", ~human & allowed), ("human", human & allowed)):
        pool = np.flatnonzero(rows)
        out[name] = rng.permutation(pool)[: cfg.samples]
    return out


def _batches(indices: np.ndarray, batch_size: int) -> list[np.ndarray]:
    """Near-equal batches of at most ``batch_size`` (size 1 only with one sample or ``batch_size`` 1)."""
    if len(indices) == 0:
        return []
    return np.array_split(indices, math.ceil(len(indices) / batch_size))


# ----- sampling -----------------------------------------------------------------------------------------


def _device(policy) -> torch.device:
    return policy._device()


def normalised_targets(policy, batch: Mapping) -> tuple[Tensor, Tensor | None]:
    """Normalised, zero-padded action (B, H, max_action_dim) and trajectory (B, H, max_traj_dim) chunks:
    the policy's own training targets for robot rows."""
    dev = _device(policy)
    b = torch.as_tensor(batch[C.ACTION]).shape[0]
    act, _ = policy._action_target(batch, torch.ones(b, dtype=torch.bool, device=dev), b, dev)
    traj = policy._trajectory_target(batch, b, dev)[0] if policy.cfg.has_trajectory_expert else None
    return act, traj


# ----- per-sample figures -------------------------------------------------------------------------------


def action_errors(policy, pred: Tensor, true: Tensor) -> dict[str, Tensor]:
    """Per sample (B,): action_mse (normalised), ee_path_error_cm and ee_final_error_cm."""
    true = true.to(pred.device).float()
    d = policy._norm(C.ACTION, pred) - policy._norm(C.ACTION, true)
    gap = torch.cumsum(pred[..., :3].float(), 1) - torch.cumsum(true[..., :3], 1)
    dist = gap.norm(dim=-1) * 100
    return {
        "action_mse": d.pow(2).mean((1, 2)),
        "ee_path_error_cm": dist.mean(1),
        "ee_final_error_cm": dist[:, -1],
    }


def chunk_phase(action: Tensor, window: int) -> Tensor:
    """(B,) index into ``PHASES`` of each raw action chunk (B, H, 7), read from its gripper commands with
    the executor's close threshold: closed at the first step (hold), closing within its first ``window``
    steps (grasp), later or never (approach)."""
    closed = action[..., 6] > C.GRIPPER_CLOSE_ABOVE
    phase = torch.where(closed[:, :window].any(1), 1, 0)
    return torch.where(closed[:, 0], 2, phase)


def plan_errors(plan: Tensor, true: Tensor, is_pad: Tensor, executed: int | None = None) -> dict[str, Tensor]:
    """Per sample (B,), NaN where undefined: ade_cm, fde_cm, plan_jitter_cm, ground_truth_jitter_cm, and
    with ``executed`` (steps) the errors over the first ``executed`` real steps.

    Padding only ever follows the real steps (a chunk runs past the episode end), so the real steps are
    the first ``n`` and a second difference is real when its last point is.
    """
    true = true.to(plan.device).float()
    valid = ~is_pad.to(plan.device).bool()
    n = valid.sum(1)
    dist = (plan.float() - true).norm(dim=-1) * 100
    nan = torch.full_like(dist[:, 0], float("nan"))
    ade = torch.where(n > 0, (dist * valid).sum(1) / n.clamp(min=1), nan)
    fde = torch.where(n > 0, dist.gather(1, (n - 1).clamp(min=0)[:, None])[:, 0], nan)
    v2 = valid[:, 2:]
    m = v2.sum(1)

    def jitter(x: Tensor) -> Tensor:
        d2 = (x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]).norm(dim=-1) * 100
        return torch.where(m > 0, (d2 * v2).sum(1) / m.clamp(min=1), nan)

    # The error split into where the plan goes and how it gets there: its mean offset from the truth over
    # the real steps (a plan that reaches the right shape at the wrong place) and the distance left once
    # that offset is removed; and where it starts against where the robot is (the truth's first point).
    err = (plan.float() - true) * valid[..., None]  # (B, L, 3)
    offset = err.sum(1) / n.clamp(min=1)[:, None]  # (B, 3)
    shape = ((plan.float() - offset[:, None] - true).norm(dim=-1) * 100 * valid).sum(1) / n.clamp(min=1)
    executed_errors = {}
    if executed is not None:
        first = valid & (torch.arange(valid.shape[1], device=valid.device) < executed)  # (B, L)
        k = first.sum(1)
        flat = (plan.float() - true)[..., :2].norm(dim=-1) * 100
        for name, d in (("executed_ade_cm", dist), ("executed_horizontal_cm", flat)):
            executed_errors[name] = torch.where(k > 0, (d * first).sum(1) / k.clamp(min=1), nan)
    return {
        "ade_cm": ade,
        "fde_cm": fde,
        **executed_errors,
        "start_cm": torch.where(n > 0, dist[:, 0], nan),
        "offset_cm": torch.where(n > 0, offset.norm(dim=-1) * 100, nan),
        "shape_cm": torch.where(n > 0, shape, nan),
        **{f"offset_{a}_cm": torch.where(n > 0, offset[:, i] * 100, nan) for i, a in enumerate("xyz")},
        "plan_jitter_cm": jitter(plan.float()),
        "ground_truth_jitter_cm": jitter(true),
    }


def plan_action_agreement(start: Tensor, action: Tensor, trajectory: Tensor, is_pad: Tensor) -> Tensor:
    """Per sample (B,), cm: mean distance of ``start`` + summed action position deltas and the trajectory.

    Robot actions run at the robot trajectory's rate (docs/data.md, the one clock), so the path after ``k + 1``
    actions is trajectory point ``k``; compared over the non-padded points (NaN where there are none).
    """
    path = start[:, None, :3].float() + torch.cumsum(action[..., :3].float(), 1)
    dist = (path - trajectory.float()).norm(dim=-1) * 100
    valid = ~is_pad.bool()
    n = valid.sum(1)
    mean = (dist * valid).sum(1) / n.clamp(min=1)
    return torch.where(n > 0, mean, torch.full_like(mean, float("nan")))


def _observation_keys(cfg) -> list[str]:
    keys = []
    if cfg.use_images:
        for cam in cfg.cameras:
            keys += [f"{C.IMAGE_PREFIX}{cam}", f"{C.IMAGE_MASK_PREFIX}{cam}"]
    if cfg.environment_state_dim:
        keys.append(C.ENVIRONMENT_STATE)
    return keys


def _roll(x: Any) -> Any:
    return torch.roll(torch.as_tensor(x), 1, 0)


def sensitivity(
    policy,
    batch: Mapping,
    t: float,
    noise_action: Tensor,
    noise_trajectory: Tensor,
    drop_prefix: bool = False,
) -> dict[str, Tensor]:
    """Per sample (B,) mean squares over the action dims and steps at flow time ``t``.

    ``noise_*`` (1, H, D) is shared by every sample, so a swap changes only what is swapped: the
    trajectory tokens (``x_traj`` rolled by one over the batch) or the observation (images, masks and
    environment state rolled the same way). Keys: ``velocity_ms`` (of the prediction), ``dv_trajectory_ms``,
    ``dv_observation_ms`` (change by each swap), ``mse``, ``mse_trajectory_swap``, ``mse_observation_swap``
    (against the target ``noise - action``).
    """
    cfg, dev = policy.cfg, _device(policy)
    act, traj = normalised_targets(policy, batch)
    b = act.shape[0]
    na, nt = noise_action.to(dev).expand_as(act), noise_trajectory.to(dev).expand_as(traj)
    tt = torch.full((b,), float(t), device=dev)
    tau = policy.trajectory_time(tt)[:, None, None]  # t itself unless the plan runs ahead
    x_act, x_traj = t * na + (1 - t) * act, tau * nt + (1 - tau) * traj
    drop = torch.ones(b, dtype=torch.bool, device=dev) if drop_prefix else None
    keys = set(_observation_keys(cfg))
    swapped = {k: (_roll(v) if k in keys else v) for k, v in batch.items()}
    da = cfg.action_dim

    def v(obs, xt):
        return policy.velocity(obs, x_act, xt, tt, drop)[0][..., :da].float()

    v0, v_traj, v_obs = v(batch, x_traj), v(batch, torch.roll(x_traj, 1, 0)), v(swapped, x_traj)
    target = (na - act)[..., :da]

    def ms(x):
        return x.pow(2).mean((1, 2))

    return {
        "velocity_ms": ms(v0),
        "dv_trajectory_ms": ms(v_traj - v0),
        "dv_observation_ms": ms(v_obs - v0),
        "mse": ms(v0 - target),
        "mse_trajectory_swap": ms(v_traj - target),
        "mse_observation_swap": ms(v_obs - target),
    }


STATE_PARTS = {"position": slice(0, 3), "orientation": slice(3, C.BODY_POSE_DIM)}  # of a body's 7 dims


def state_part_sensitivity(
    policy, batch: Mapping, t: float, noise_action: Tensor, noise_trajectory: Tensor
) -> dict[str, Tensor]:
    """Per sample (B,) mean squares of the change of the action velocity (and the trajectory velocity, with
    a trajectory expert) at flow time ``t`` when one part of the environment state, a body's position or
    its orientation (``STATE_PARTS`` of each ``BODY_POSE_DIM`` slice), is swapped with another sample's
    (rolled by one), and when the whole environment state is. A policy that moves more with a part that
    should not matter (a round body's turn, a distractor) than with the one the task is about has found
    a shortcut. Keys ``{part}.body{k}.dv_action_ms`` / ``.dv_trajectory_ms``, ``all.*`` for the whole."""
    cfg, dev = policy.cfg, _device(policy)
    act, traj = normalised_targets(policy, batch)
    b = act.shape[0]
    tt = torch.full((b,), float(t), device=dev)
    x_act = t * noise_action.to(dev).expand_as(act) + (1 - t) * act
    x_traj = None
    if traj is not None:
        tau = policy.trajectory_time(tt)[:, None, None]
        x_traj = tau * noise_trajectory.to(dev).expand_as(traj) + (1 - tau) * traj
    env = torch.as_tensor(batch[C.ENVIRONMENT_STATE])

    def v(env_state: Tensor) -> tuple[Tensor, Tensor | None]:
        va, vt = policy.velocity({**batch, C.ENVIRONMENT_STATE: env_state}, x_act, x_traj, tt, None)
        vt = None if vt is None else vt[..., : cfg.trajectory_dim].float()
        return va[..., : cfg.action_dim].float(), vt

    def ms(x: Tensor) -> Tensor:
        return x.pow(2).mean((1, 2))

    base = v(env)
    swaps = {"all": _roll(env)}
    for k in range(env.shape[-1] // C.BODY_POSE_DIM):
        for part, sl in STATE_PARTS.items():
            dims = slice(k * C.BODY_POSE_DIM + sl.start, k * C.BODY_POSE_DIM + sl.stop)
            swapped = env.clone()
            swapped[:, dims] = _roll(env[:, dims])
            swaps[f"{part}.body{k}"] = swapped
    out = {}
    for name, env_state in swaps.items():
        va, vt = v(env_state)
        out[f"{name}.dv_action_ms"] = ms(va - base[0])
        if vt is not None:
            out[f"{name}.dv_trajectory_ms"] = ms(vt - base[1])
    return out


FEEDBACK_DIRECTIONS = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))


def endpoint_feedback(
    policy,
    batch: Mapping,
    noise: Mapping[str, Tensor],
    base: Tensor,
    steps: int,
    shift_m: float,
    horizon: int,
) -> Tensor:
    """(B,) feedback gain of each sample (module docstring, ``endpoint_feedback``): the endpoint is moved
    ``shift_m`` in each of ``FEEDBACK_DIRECTIONS``, in ``observation.state`` (its first 3 dims) and in
    every body's relative position (``BODY_POSE_DIM`` slices of the environment state), the chunk is
    sampled with the same ``noise``, and its first ``horizon`` position deltas are compared with those of
    ``base`` (B, H, 7 raw actions of the unshifted observation): the share of the shift they take back,
    mean over the directions."""
    state, env = torch.as_tensor(batch[C.STATE]), torch.as_tensor(batch[C.ENVIRONMENT_STATE])
    if env.shape[-1] % C.BODY_POSE_DIM:
        raise ValueError(
            f"the environment state has {env.shape[-1]} dims, not {C.BODY_POSE_DIM} per body "
            "(position relative to the endpoint, quaternion): endpoint_feedback cannot shift it"
        )
    b, bodies = env.shape[0], env.shape[-1] // C.BODY_POSE_DIM
    before = base[:, :horizon, :3].float().sum(1)  # (B, 3)
    gains = []
    for dx, dy in FEEDBACK_DIRECTIONS:
        d = torch.tensor([dx, dy, 0.0], dtype=state.dtype, device=state.device) * shift_m
        moved = state.clone()
        moved[:, :3] += d
        seen = env.clone().view(b, bodies, C.BODY_POSE_DIM)
        seen[..., :3] -= d.to(env.dtype)
        obs = {**batch, C.STATE: moved, C.ENVIRONMENT_STATE: seen.view(b, -1)}
        after = policy.sample(obs, noise=noise, num_steps=steps)["action"][:, :horizon, :3].float().sum(1)
        gains.append((after - before) @ (-d.float()) / shift_m**2)
    return torch.stack(gains).mean(0)


# ----- the whole diagnosis ------------------------------------------------------------------------------


class _Acc:
    """Per-sample values by dotted name, concatenated at the end."""

    def __init__(self):
        self.values: dict[str, list[np.ndarray]] = {}

    def add(self, prefix: str, per_sample: Mapping[str, Any]) -> None:
        for k, v in per_sample.items():
            arr = v.detach().float().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v, np.float64)
            self.values.setdefault(f"{prefix}.{k}", []).append(np.atleast_1d(arr).astype(np.float64))

    def get(self, name: str) -> np.ndarray:
        parts = self.values.get(name)
        return np.concatenate(parts) if parts else np.zeros(0)


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(f"{x:.6g}")


def _mean_sem(values: np.ndarray) -> tuple[float | None, float | None, int]:
    v = values[np.isfinite(values)]
    if len(v) == 0:
        return None, None, 0
    sem = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else None
    return _num(float(v.mean())), _num(sem) if sem is not None else None, len(v)


def _group(acc: _Acc, prefix: str, names: Sequence[str], rows: np.ndarray | None = None) -> dict[str, Any]:
    """Mean and standard error of each per-sample figure ``prefix.name``, over ``rows`` (a mask) or all."""
    out: dict[str, Any] = {}
    for name in names:
        values = acc.get(f"{prefix}.{name}")
        mean, sem, n = _mean_sem(values if rows is None else values[rows])
        out["samples"] = max(out.get("samples", 0), n)
        out[name], out[f"{name}_sem"] = mean, sem
    return out


def _to_batch(samples: TorchDataset, idx: np.ndarray, cfg, dev) -> dict[str, Any]:
    batch = default_collate([samples[int(i)] for i in idx])
    if cfg.environment_state_dim and C.ENVIRONMENT_STATE not in batch:  # human-only data: the loader's zeros
        batch[C.ENVIRONMENT_STATE] = torch.zeros(len(idx), cfg.environment_state_dim)
    return {k: v.to(dev) if isinstance(v, Tensor) else v for k, v in batch.items()}


def _take(batch: Mapping[str, Any], rows: Tensor) -> dict[str, Any]:
    """The frames of a collated batch where ``rows`` (B,) bool is set: tensors and per-frame lists alike."""
    keep = rows.nonzero().flatten().tolist()
    return {
        k: v[rows] if isinstance(v, Tensor) else [v[i] for i in keep] if isinstance(v, list) else v
        for k, v in batch.items()
    }


def _noise(cfg, n: int, seed: int, dev) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    na = torch.randn(n, cfg.chunk, cfg.max_action_dim, generator=g)
    nt = torch.randn(n, cfg.chunk, cfg.max_trajectory_dim, generator=g)
    return na.to(dev), nt.to(dev)


def _example(kind: str, index: int, batch: Mapping, j: int, plan: Tensor | None) -> dict[str, Any]:
    """One sample for the plot and the JSON: positions in m, rounded to 0.1 mm."""

    def m(x: Tensor) -> list:
        return np.round(x.float().cpu().numpy().astype(np.float64), 4).tolist()

    return {
        "embodiment": kind,
        "index": index,
        "start": m(batch[C.TRAJECTORY_STATE][j]),
        "ground_truth": m(batch[C.TRAJECTORY][j]),
        "is_pad": batch[C.TRAJECTORY_IS_PAD][j].bool().cpu().tolist(),
        "plan": None if plan is None else m(plan[j]),
    }


def _robot_figures(policy, batch, out, na, nt, steps, acc: _Acc, cfg: DiagnoseConfig, shared) -> None:
    """Teacher forcing, plan/action agreement and plan sensitivity of one batch of robot frames."""
    true = batch[C.ACTION]
    window = max(1, round(cfg.grasp_window_s * policy.cfg.control_hz))
    phase = chunk_phase(true, window)
    acc.add("teacher_forcing", {"phase": phase})
    acc.add("teacher_forcing.prefix_kept.plan", action_errors(policy, out["action"], true))
    if policy.cfg.environment_state_dim and C.ENVIRONMENT_STATE in batch and len(true) >= 2:
        t = min(cfg.times, key=lambda x: abs(x - 0.5))
        acc.add("state_sensitivity", state_part_sensitivity(policy, batch, t, *shared))
    env = batch.get(C.ENVIRONMENT_STATE)
    if policy.cfg.environment_state_dim and env is not None and env.shape[-1] % C.BODY_POSE_DIM == 0:
        horizon = _feedback_horizon(policy.cfg, cfg)
        noise = {"action": na, "trajectory": nt} if policy.cfg.has_trajectory_expert else {"action": na}
        # Only frames with the gripper open are reported (FEEDBACK_PHASES): the held ones are not sampled.
        rows = phase < len(FEEDBACK_PHASES)
        gain = torch.full((len(true),), float("nan"), device=true.device)
        if rows.any():
            gain[rows] = endpoint_feedback(
                policy,
                _take(batch, rows),
                _take(noise, rows),
                out["action"][rows],
                steps,
                cfg.feedback_shift_m,
                horizon,
            )
        acc.add("endpoint_feedback", {"gain": gain})
    if not policy.cfg.has_trajectory_expert:
        return
    _, traj = normalised_targets(policy, batch)
    for prefix in PREFIX_MODES:
        for mode in TRAJECTORY_MODES:
            if prefix == "prefix_kept" and mode == "plan":
                continue  # that is plain sampling, done above
            drop = prefix == "prefix_dropped"
            pred = sample_with_trajectory(policy, batch, na, nt, mode, traj, drop, steps)["action"]
            acc.add(f"teacher_forcing.{prefix}.{mode}", action_errors(policy, pred, true))
    start, pad = batch[C.TRAJECTORY_STATE], batch[C.TRAJECTORY_IS_PAD]
    acc.add(
        "plan_quality.plan_action_agreement",
        {
            "plan_vs_sampled_actions_cm": plan_action_agreement(start, out["action"], out["trajectory"], pad),
            "ground_truth_vs_true_actions_cm": plan_action_agreement(start, true, batch[C.TRAJECTORY], pad),
        },
    )
    if len(true) < 2:
        return
    for t in cfg.times:
        for prefix in PREFIX_MODES:
            s = sensitivity(policy, batch, t, *shared, drop_prefix=prefix == "prefix_dropped")
            acc.add(f"plan_sensitivity.{t:g}.{prefix}", s)


def _feedback_horizon(mcfg, cfg: DiagnoseConfig) -> int:
    """Actions of ``endpoint_feedback``: ``feedback_horizon_s`` at the control rate, within one chunk."""
    return min(mcfg.chunk, max(1, round(cfg.feedback_horizon_s * mcfg.control_hz)))


def diagnose(
    policy,
    samples: TorchDataset,
    cfg: DiagnoseConfig | None = None,
    indices: Mapping[str, np.ndarray] | None = None,
    progress: Callable[[Iterator], Iterator] | None = None,
    body_names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Every figure of the module docstring for ``policy`` on ``samples`` (a torch Dataset of samples in
    the contract's form, raw units): a JSON-ready dict. ``indices`` ({"robot", "human"} item indices)
    defaults to :func:`select_indices`; ``progress`` wraps the batch iterator (e.g. ``tqdm``);
    ``body_names`` names the environment state's bodies (the task's ``bodies``) in its sensitivity block."""
    cfg = cfg or DiagnoseConfig()
    if not cfg.grasp_window_s > 0:
        raise ValueError(f"grasp_window_s must be > 0 seconds, got {cfg.grasp_window_s}")
    if not (cfg.feedback_shift_m > 0 and cfg.feedback_horizon_s > 0):
        raise ValueError(
            f"feedback_shift_m and feedback_horizon_s must be > 0, got {cfg.feedback_shift_m} and "
            f"{cfg.feedback_horizon_s}"
        )
    mcfg, dev = policy.cfg, _device(policy)
    indices = indices if indices is not None else select_indices(samples, cfg)
    robot_idx, human_idx = (np.asarray(indices.get(k, []), np.int64) for k in ("robot", "human"))
    if not mcfg.has_trajectory_expert:
        human_idx = human_idx[:0]  # nothing to measure on human frames without plans
    if len(robot_idx) == 0 and len(human_idx) == 0:
        raise ValueError("no frames to diagnose: the datasets (or the --episodes chosen) have none")
    policy.eval()
    steps = cfg.num_steps or mcfg.num_steps
    dtype = torch.bfloat16 if cfg.autocast == "bf16" else None
    ctx = torch.autocast(dev.type, dtype=dtype) if dtype else contextlib.nullcontext()
    # Fixed noise per frame (the same in every mode), and one draw shared by all frames for the swaps.
    na_all, nt_all = _noise(mcfg, len(robot_idx) + len(human_idx), cfg.seed, dev)
    shared = _noise(mcfg, 1, cfg.seed + 1, dev)
    acc, examples = _Acc(), []
    jobs, start = [], 0
    for kind, idx in (("robot", robot_idx), ("human", human_idx)):
        for b in _batches(idx, cfg.batch_size):
            jobs.append((kind, b, slice(start, start + len(b))))
            start += len(b)
    with torch.inference_mode(), ctx:
        for kind, idx, rows in (progress or iter)(iter(jobs)):
            batch = _to_batch(samples, idx, mcfg, dev)
            na, nt = na_all[rows], nt_all[rows]
            noise = {"action": na, "trajectory": nt} if mcfg.has_trajectory_expert else {"action": na}
            out = policy.sample(batch, noise=noise, num_steps=steps, autocast_dtype=dtype)
            plan = out.get("trajectory")
            if plan is not None:
                errors = plan_errors(
                    plan, batch[C.TRAJECTORY], batch[C.TRAJECTORY_IS_PAD], _feedback_horizon(mcfg, cfg)
                )
                acc.add(f"plan_quality.{kind}", errors)
            shown = sum(e["embodiment"] == kind for e in examples)
            for j in range(min(cfg.plot_samples - shown, len(idx))):
                examples.append(_example(kind, int(idx[j]), batch, j, plan))
            if kind == "robot":
                _robot_figures(policy, batch, out, na, nt, steps, acc, cfg, shared)
    report = _report(acc, policy, cfg, steps, len(robot_idx), len(human_idx), body_names)
    report["examples"] = examples
    return report


def _report(
    acc: _Acc,
    policy,
    cfg: DiagnoseConfig,
    steps: int,
    n_robot: int,
    n_human: int,
    body_names: Sequence[str] | None = None,
) -> dict:
    mcfg = policy.cfg
    expert = mcfg.has_trajectory_expert
    reasons: dict[str, str] = {}
    no_expert = NO_EXPERT.format(variant=mcfg.variant)
    action_names = ("action_mse", "ee_path_error_cm", "ee_final_error_cm")

    tf: dict[str, Any] = {"units": {k: UNITS[k] for k in action_names}}
    for prefix in PREFIX_MODES:
        tf[prefix] = {}
        for mode in TRAJECTORY_MODES:
            name = f"teacher_forcing.{prefix}.{mode}"
            if n_robot == 0:
                tf[prefix][mode] = None
                reasons[name] = "no robot frames among the datasets given (actions are needed)"
            elif not expert and (mode != "plan" or prefix == "prefix_dropped"):
                tf[prefix][mode] = None
                reasons[name] = no_expert
            else:
                tf[prefix][mode] = _group(acc, name, action_names)
    phase = acc.get("teacher_forcing.phase")
    by_phase: dict[str, Any] = {
        "phases": "by the dataset chunk's gripper, prefix kept (module docstring)",
        "grasp_window_s": cfg.grasp_window_s,
    }
    for i, kind in enumerate(PHASES):
        by_phase[kind] = {}
        for mode in TRAJECTORY_MODES:
            name, kept = f"teacher_forcing.prefix_kept.{mode}", tf["prefix_kept"][mode]
            by_phase[kind][mode] = None if kept is None else _group(acc, name, action_names, phase == i)
    tf["by_phase"] = by_phase

    pq: dict[str, Any] | None = None
    if not expert:
        reasons["plan_quality"] = no_expert
    else:
        pq = {
            "units": {
                "ade_cm": UNITS["ade_cm"],
                "fde_cm": UNITS["fde_cm"],
                "executed_ade_cm": UNITS["executed_ade_cm"],
                "executed_horizontal_cm": UNITS["executed_horizontal_cm"],
                "start_cm": UNITS["start_cm"],
                "offset_cm": UNITS["offset_cm"],
                "shape_cm": UNITS["shape_cm"],
                **{f"offset_{a}_cm": UNITS["offset_xyz_cm"] for a in "xyz"},
                "plan_jitter_cm": UNITS["jitter_cm"],
                "ground_truth_jitter_cm": UNITS["jitter_cm"],
                "plan_action_agreement": UNITS["agreement_cm"],
            }
        }
        names = (
            "ade_cm",
            "fde_cm",
            "executed_ade_cm",
            "executed_horizontal_cm",
            "start_cm",
            "offset_cm",
            "shape_cm",
            *(f"offset_{a}_cm" for a in "xyz"),
            "plan_jitter_cm",
            "ground_truth_jitter_cm",
        )
        for kind, n in (("robot", n_robot), ("human", n_human)):
            pq[kind] = _group(acc, f"plan_quality.{kind}", names) if n else None
            if not n:
                reasons[f"plan_quality.{kind}"] = f"no {kind} frames among the datasets given"
        agree = _group(
            acc,
            "plan_quality.plan_action_agreement",
            ("plan_vs_sampled_actions_cm", "ground_truth_vs_true_actions_cm"),
        )
        if agree.get("samples"):
            pq["plan_action_agreement"] = agree
        else:
            pq["plan_action_agreement"] = None
            reasons["plan_quality.plan_action_agreement"] = (
                "no robot frame with a non-padded trajectory point"
            )

    ps: dict[str, Any] | None = None
    if not expert:
        reasons["plan_sensitivity"] = no_expert
    elif n_robot < 2 or cfg.batch_size < 2:
        reasons["plan_sensitivity"] = (
            "needs batches of at least 2 robot frames (each is swapped with another in its batch)"
        )
    else:
        ps = {
            "units": {
                "rms_velocity": UNITS["velocity_rms"],
                "rms_dv_trajectory_swap": UNITS["velocity_rms"],
                "rms_dv_observation_swap": UNITS["velocity_rms"],
                "ratio": "rms_dv_trajectory_swap / rms_dv_observation_swap",
                "velocity_mse": UNITS["velocity_mse"],
            },
            "swapped_observation": _observation_keys(mcfg),
            "by_time": [],
        }
        for t in cfg.times:
            row: dict[str, Any] = {"t": t}
            for prefix in PREFIX_MODES:
                row[prefix] = _sensitivity_row(acc, f"plan_sensitivity.{t:g}.{prefix}")
            ps["by_time"].append(row)

    ss, ss_reason = _state_sensitivity(acc, mcfg, cfg, body_names)
    if ss is None:
        reasons["environment_state_sensitivity"] = ss_reason
    fb, fb_reason = _feedback(acc, mcfg, cfg)
    if fb is None:
        reasons["endpoint_feedback"] = fb_reason
    report = {
        "variant": mcfg.variant,
        "has_trajectory_expert": expert,
        "settings": {**dataclasses.asdict(cfg), "num_steps": steps},
        "samples": {"robot": n_robot, "human": n_human},
        "teacher_forcing": tf,
        "plan_quality": pq,
        "plan_sensitivity": ps,
        "environment_state_sensitivity": ss,
        "endpoint_feedback": fb,
    }
    report["summary"] = _summary(report)
    report["null_reasons"] = reasons
    return report


def _state_sensitivity(
    acc: _Acc, mcfg, cfg: DiagnoseConfig, body_names: Sequence[str] | None
) -> tuple[dict[str, Any] | None, str]:
    """The ``environment_state_sensitivity`` block (rms changes, and each part's over the whole swap's), or
    None and why."""
    if not mcfg.environment_state_dim:
        return None, "the model reads no environment state"
    if not len(acc.get("state_sensitivity.all.dv_action_ms")):
        return None, "needs batches of at least 2 robot frames with an environment state"

    def rms(name: str) -> float | None:
        v = acc.get(f"state_sensitivity.{name}")
        return _num(math.sqrt(float(v.mean()))) if len(v) else None

    outputs = ["action", *(["trajectory"] if mcfg.has_trajectory_expert else [])]
    whole = {o: rms(f"all.dv_{o}_ms") for o in outputs}
    n = sum(
        1 for k in acc.values if k.startswith("state_sensitivity.position.") and k.endswith(".dv_action_ms")
    )
    names = (
        list(body_names)
        if body_names is not None and len(body_names) == n
        else [f"body {k}" for k in range(n)]
    )
    bodies = []
    for k, name in enumerate(names):
        row: dict[str, Any] = {"body": name}
        for part in STATE_PARTS:
            row[part] = {}
            for o in outputs:
                d = rms(f"{part}.body{k}.dv_{o}_ms")
                row[part][o] = {
                    "rms_dv": d,
                    "share": _num(d / whole[o]) if d is not None and whole[o] else None,
                }
        bodies.append(row)
    block = {
        "units": {
            "rms_dv": UNITS["velocity_rms"],
            "share": "rms_dv of the part swapped / rms_dv of the whole environment state swapped",
        },
        "t": min(cfg.times, key=lambda x: abs(x - 0.5)),
        "whole": whole,
        "bodies": bodies,
    }
    return block, ""


def _feedback(acc: _Acc, mcfg, cfg: DiagnoseConfig) -> tuple[dict[str, Any] | None, str]:
    """The ``endpoint_feedback`` block (gain by phase, gripper open), or None and why."""
    if not mcfg.environment_state_dim:
        return None, "the model reads no environment state (the endpoint cannot be displaced in it)"
    gain, phase = acc.get("endpoint_feedback.gain"), acc.get("teacher_forcing.phase")
    if not len(gain) or len(gain) != len(phase):
        return None, (
            f"needs robot frames whose environment state is {C.BODY_POSE_DIM} dims per body (position "
            "relative to the endpoint, quaternion), as the simulation's"
        )
    block: dict[str, Any] = {
        "units": {"gain": UNITS["gain"]},
        "shift_m": cfg.feedback_shift_m,
        "horizon_steps": _feedback_horizon(mcfg, cfg),
        "directions": [list(d) for d in FEEDBACK_DIRECTIONS],
    }
    for i, kind in enumerate(FEEDBACK_PHASES):
        block[kind] = _group(acc, "endpoint_feedback", ("gain",), phase == i)
    return block, ""


def _sensitivity_row(acc: _Acc, name: str) -> dict[str, Any]:
    def rms(key: str) -> float | None:
        v = acc.get(f"{name}.{key}")
        return _num(math.sqrt(float(v.mean()))) if len(v) else None

    def mean(key: str) -> float | None:
        v = acc.get(f"{name}.{key}")
        return _num(float(v.mean())) if len(v) else None

    d_traj, d_obs = rms("dv_trajectory_ms"), rms("dv_observation_ms")
    return {
        "samples": len(acc.get(f"{name}.mse")),
        "rms_velocity": rms("velocity_ms"),
        "rms_dv_trajectory_swap": d_traj,
        "rms_dv_observation_swap": d_obs,
        "ratio": _num(d_traj / d_obs) if d_traj is not None and d_obs else None,
        "velocity_mse": mean("mse"),
        "velocity_mse_trajectory_swap": mean("mse_trajectory_swap"),
        "velocity_mse_observation_swap": mean("mse_observation_swap"),
    }


def _summary(report: Mapping[str, Any]) -> dict[str, Any]:
    """Headline numbers and a plain reading of them."""
    tf = report["teacher_forcing"]["prefix_kept"]
    mse = {m: (tf[m] or {}).get("action_mse") for m in TRAJECTORY_MODES}
    ratio = t = None
    ps = report["plan_sensitivity"]
    if ps and ps["by_time"]:
        row = min(ps["by_time"], key=lambda r: abs(r["t"] - 0.5))
        ratio, t = row["prefix_kept"]["ratio"], row["t"]
    follows = None if ratio is None else bool(ratio >= FOLLOWS_PLAN_RATIO)
    reading = []
    if ratio is not None:
        reading.append(
            f"swapping the trajectory tokens moves the action velocity by {ratio:.0%} of what swapping the "
            f"observation does (t={t:g}); the action expert "
            f"{'follows' if follows else 'barely uses'} its plan "
            f"by the >= {FOLLOWS_PLAN_RATIO:.0%} reading"
        )
    if mse["plan"] and mse["noise"] is not None:
        reading.append(
            f"pure-noise trajectory tokens change the action error by {mse['noise'] / mse['plan'] - 1:+.1%} "
            "against the policy's own plan (a large rise would mean the actions use the plan)"
        )
    if mse["plan"] and mse["ground_truth"] is not None:
        reading.append(
            f"ground-truth trajectory tokens change it by {mse['ground_truth'] / mse['plan'] - 1:+.1%} "
            "(a large drop would mean a better plan gives better actions)"
        )
    by_phase = report["teacher_forcing"]["by_phase"]
    phase_mse = {k: (by_phase[k]["plan"] or {}).get("action_mse") for k in PHASES}
    if all(v is not None for v in phase_mse.values()):
        reading.append(
            "action error with its own plan by phase: "
            + ", ".join(
                f"{k} {v:.3g} ({by_phase[k]['plan']['samples']} frames)" for k, v in phase_mse.items()
            )
        )
    ss = report.get("environment_state_sensitivity")
    if ss:
        parts = [
            (row[part]["action"]["share"], f"{row['body']} {part}")
            for row in ss["bodies"]
            for part in STATE_PARTS
            if row[part]["action"]["share"] is not None
        ]
        if parts:
            top = sorted(parts, reverse=True)[:3]
            reading.append(
                "the environment-state parts the action velocity moves with most, as a share of swapping all "
                "of it: " + ", ".join(f"{name} {share:.0%}" for share, name in top)
            )
    fb = report.get("endpoint_feedback") or {}
    gains = {k: (fb.get(k) or {}).get("gain") for k in FEEDBACK_PHASES}
    shown = [f"{gains[k]:.0%} of it on {k} frames" for k in FEEDBACK_PHASES if gains[k] is not None]
    if shown:
        reading.append(
            f"displaced {fb['shift_m'] * 100:g} cm, the endpoint's next {fb['horizon_steps']} actions take back "
            + ", ".join(shown)
            + " (100%: closed loop; 0%: the demonstrations replayed open loop)"
        )
    return {
        "feedback_gain": gains,
        "action_mse_plan": mse["plan"],
        "action_mse_plan_by_phase": phase_mse,
        "action_mse_ground_truth": mse["ground_truth"],
        "action_mse_noise": mse["noise"],
        "sensitivity_ratio": ratio,
        "sensitivity_t": t,
        "follows_plan": follows,
        "follows_plan_criterion": (
            f"plan_sensitivity ratio at the t nearest 0.5 (prefix kept) >= {FOLLOWS_PLAN_RATIO}"
        ),
        "reading": reading,
    }


# ----- closed loop --------------------------------------------------------------------------------------


def _closed_loop_config(policy, task: str, trials: int, seed: int, trained_tasks, max_steps: int | None):
    """The trials' EvalConfig; an unknown task, a bad trial range or an untrained task fail here."""
    from traj2action.eval import evaluate as ev
    from traj2action.sim import get_task

    sim_task = get_task(task)
    ev.check_trained_for(task, trained_tasks, "the checkpoint")
    hz = float(getattr(policy.cfg, "control_hz", 30.0))  # chunks execute at the rate they were trained at
    steps = max_steps or round(sim_task.max_seconds * hz)
    ecfg = ev.EvalConfig(trials=trials, seed=seed, videos=0, max_steps=steps, control_hz=hz)
    ev.trial_indices(ecfg)
    return ecfg


def closed_loop(
    policy,
    task: str,
    trials: int,
    seed: int = 0,
    trained_tasks: Sequence[str] | None = None,
    max_steps: int | None = None,
    device: str = "cpu",
    progress: bool = False,
    make_robot: Callable[..., Any] | None = None,
) -> dict[str, Any]:
    """Success on the first ``trials`` fixed configurations of ``task`` with the policy's own plan
    (``plan``) and with pure-noise trajectory tokens (``noise``, :class:`NoisePlanPolicy`; null without a
    trajectory expert). Both modes draw the same noise per trial (the evaluation seeds trial k with
    seed + k)."""
    from traj2action.eval import evaluate as ev
    from traj2action.serve.policy import InferenceConfig, ModelPolicy

    mcfg = policy.cfg
    ecfg = _closed_loop_config(policy, task, trials, seed, trained_tasks, max_steps)
    steps, hz = ecfg.max_steps, ecfg.control_hz
    metric = ev.task_metric(task)
    robot = (make_robot or ev.make_sim_robot)(task, mcfg.vision.image_size, ecfg.control_hz)
    modes = {"plan": policy, "noise": NoisePlanPolicy(policy) if mcfg.has_trajectory_expert else None}
    out: dict[str, Any] = {
        "task": task,
        "trials": trials,
        "metric": metric,
        "max_steps": steps,
        "control_hz": hz,
    }
    threads = torch.get_num_threads()
    torch.set_num_threads(ecfg.torch_threads)
    robot.connect()
    try:
        for mode, p in modes.items():
            if p is None:
                out[mode] = None
                continue
            fn = ModelPolicy(p, InferenceConfig(device=device))
            rows, _, _ = ev.run_trials(
                robot, fn, task, metric, ecfg, progress=progress, policy_images=mcfg.use_images
            )
            out[mode] = {
                "summary": ev.summary_of(rows, metric),
                "successes": [bool(r["success"]) for r in rows],
            }
    finally:
        robot.disconnect()
        torch.set_num_threads(threads)
    return out


# ----- checkpoint -> files ------------------------------------------------------------------------------


def _checkpoint_path(checkpoint: Path) -> Path:
    from traj2action.model.pretrained import CONFIG, WEIGHTS
    from traj2action.train import checkpoint as ck

    checkpoint = Path(checkpoint)
    if (checkpoint / WEIGHTS).is_file() and (checkpoint / CONFIG).is_file():
        return checkpoint  # a bare save_pretrained folder
    return ck.resolve_checkpoint(checkpoint)


def _data_config(path: Path):
    """The checkpoint's DataConfig (trajectory fps), or the defaults for a bare pretrained folder."""
    import json

    from traj2action.config import ConfigError, from_dict
    from traj2action.train import checkpoint as ck
    from traj2action.train.config import DataConfig

    f = path / ck.TRAIN_CONFIG
    if not f.is_file():
        return DataConfig()
    try:
        return from_dict(DataConfig, json.loads(f.read_text()).get("data", {}), strict=False)
    except (ConfigError, ValueError, TypeError):
        return DataConfig()


def _sim_task_of(prompts: Sequence[str]) -> str | None:
    """The simulation task all of a checkpoint's training prompts belong to, or None (none, or several)."""
    from traj2action.eval.evaluate import task_prompts
    from traj2action.sim import TASKS

    found = [n for n in TASKS if prompts and set(prompts) <= task_prompts(n)]
    return found[0] if len(found) == 1 else None


def diagnose_checkpoint(
    checkpoint: str | Path,
    data: Sequence[str | Path],
    out_dir: str | Path | None = None,
    cfg: DiagnoseConfig | None = None,
    trials: int = 0,
    task: str | None = None,
    device: str = "cpu",
    progress: bool = False,
) -> dict[str, Any]:
    """Load a checkpoint (a run: its latest), diagnose it on ``data``; write diagnose.json and diagnose.png
    to ``out_dir`` when given. ``trials`` > 0 with ``task`` adds :func:`closed_loop`."""
    from traj2action.eval.evaluate import load_policy
    from traj2action.sim import get_task
    from traj2action.train import checkpoint as ck

    from .report import write_json

    cfg = cfg or DiagnoseConfig()
    if bool(trials) != bool(task):
        raise ValueError("closed-loop success needs both --trials N and --task T")
    path = _checkpoint_path(Path(checkpoint))
    policy = load_policy(path).to(device)
    samples = open_samples(data, policy.cfg, _data_config(path))
    trained = ck.load_data_summary(path)
    if trials:  # fail before the offline figures, not after
        _closed_loop_config(policy, task, trials, cfg.seed, trained.get("tasks"), None)
    train_roots = {str(Path(d["root"]).resolve()) for d in trained.get("datasets", []) if isinstance(d, dict)}
    warnings = [
        f"{ds.root} was used to train this checkpoint: the figures are on training data, not held-out data"
        for ds in samples.datasets
        if str(Path(ds.root).resolve()) in train_roots
    ]
    wrap = None
    if progress:
        from tqdm import tqdm

        def wrap(it):
            return tqdm(list(it), desc="diagnose", unit="batch", dynamic_ncols=True)

    sim_task = task or _sim_task_of(trained.get("tasks") or [])
    bodies = get_task(sim_task).bodies if sim_task else None
    report = diagnose(policy, samples, cfg, progress=wrap, body_names=bodies)
    report = {
        "checkpoint": str(path),
        "datasets": [
            {
                "root": str(ds.root),
                "embodiment": ds.embodiment,
                "episodes": ds.num_episodes,
                "frames": ds.num_frames,
                "trajectory_stride": stride,
            }
            for ds, stride in zip(samples.datasets, samples.strides, strict=True)
        ],
        **report,
        "warnings": warnings,
    }
    if trials:
        report["closed_loop"] = closed_loop(
            policy,
            task,
            trials,
            seed=cfg.seed,
            trained_tasks=trained.get("tasks"),
            device=device,
            progress=progress,
        )
        if report["closed_loop"]["noise"] is None:
            report["null_reasons"]["closed_loop.noise"] = NO_EXPERT.format(variant=policy.cfg.variant)
    else:
        report["closed_loop"] = None
        report["null_reasons"]["closed_loop"] = "not requested (--trials N --task T)"
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        plot_diagnosis(out / PLOT, report, f"{policy.cfg.variant} - {path.name}")
        report["plot"] = PLOT
        write_json(out / REPORT, report)
    return report


# ----- plot ---------------------------------------------------------------------------------------------


def plot_diagnosis(path: Path, report: Mapping[str, Any], title: str) -> None:
    """Top (x-y) and side (x-z) views of the report's example plans (dashed) against the ground truth
    (solid), the teacher-forcing action errors as bars, and the plan-sensitivity velocity changes by t."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    colours = {"robot": plt.get_cmap("Blues"), "human": plt.get_cmap("Oranges")}
    examples = report.get("examples") or []
    for col, (a, b, names) in enumerate(((0, 1, "xy"), (0, 2, "xz"))):
        ax = axes[0, col]
        for ex in examples:
            kind = ex["embodiment"]
            same = [e for e in examples if e["embodiment"] == kind]
            c = colours.get(kind, colours["robot"])(0.45 + 0.5 * same.index(ex) / max(1, len(same)))
            start, real = np.asarray(ex["start"]), ~np.asarray(ex["is_pad"], bool)
            gt = np.vstack([start[None], np.asarray(ex["ground_truth"])[real]])
            label = f"{kind} #{ex['index']}"
            ax.plot(gt[:, a], gt[:, b], "-", color=c, lw=1.8, label=f"{label} ground truth")
            ax.plot(start[a], start[b], "o", color=c, ms=4)
            if ex["plan"] is not None:
                plan = np.vstack([start[None], np.asarray(ex["plan"])[real]])
                ax.plot(plan[:, a], plan[:, b], "--", color=c, lw=1.2, label=f"{label} plan")
        ax.set_xlabel(f"{names[0]} (m)")
        ax.set_ylabel(f"{names[1]} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"plans (dashed) vs ground truth (solid), {names} view")
        if col == 0 and examples:
            ax.legend(loc="best", fontsize=6)
    if not report["has_trajectory_expert"]:
        axes[0, 0].text(
            0.02, 0.95, "no trajectory expert: no plans", transform=axes[0, 0].transAxes, va="top"
        )

    ax = axes[1, 0]
    tf = report["teacher_forcing"]
    x = np.arange(len(TRAJECTORY_MODES))
    for k, prefix in enumerate(PREFIX_MODES):
        vals = [((tf[prefix] or {}).get(m) or {}).get("action_mse") for m in TRAJECTORY_MODES]
        errs = [((tf[prefix] or {}).get(m) or {}).get("action_mse_sem") for m in TRAJECTORY_MODES]
        ax.bar(
            x + (k - 0.5) * 0.38,
            [np.nan if v is None else v for v in vals],
            0.38,
            yerr=[0 if e is None else e for e in errs],
            label=prefix.replace("_", " "),
            capsize=3,
        )
    ax.set_xticks(x, ["own plan", "ground truth", "pure noise"])
    ax.set_ylabel("action MSE (normalised units^2)")
    ax.set_title("teacher forcing: action error by trajectory tokens")
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    ps = report["plan_sensitivity"]
    if ps:
        times = [r["t"] for r in ps["by_time"]]
        xt = np.arange(len(times))
        for k, (key, label) in enumerate(
            (
                ("rms_dv_trajectory_swap", "trajectory tokens swapped"),
                ("rms_dv_observation_swap", "observation swapped"),
            )
        ):
            vals = [r["prefix_kept"][key] for r in ps["by_time"]]
            ax.bar(xt + (k - 0.5) * 0.38, [np.nan if v is None else v for v in vals], 0.38, label=label)
        ax.set_xticks(xt, [f"t={t:g}" for t in times])
        ax.set_ylabel("rms change of action velocity (normalised)")
        ax.legend(fontsize=8)
    else:
        reason = report["null_reasons"].get("plan_sensitivity", "n/a")
        ax.text(0.5, 0.5, reason, ha="center", va="center", transform=ax.transAxes, wrap=True, fontsize=8)
        ax.set_axis_off()
    ax.set_title("plan sensitivity (prefix kept)")
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
