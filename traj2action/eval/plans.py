"""Which plan the action expert acts on in closed loop: its own, pure noise, or the robot operator's.

``traj2action eval --plan own|noise|oracle``. ``own`` is the policy as trained (``policy.sample``). The other
two replace the trajectory tokens at every Euler step, behind the ``sample`` / ``cfg`` / ``eval`` face that
``ModelPolicy`` uses: ``noise`` with the trajectory noise itself (a plan that says nothing), ``oracle``
with the scripted robot operator's path from the scene as it is (:mod:`traj2action.sim.oracle`), noised to
the trajectory's flow time as in training (``t * noise + (1 - t) * T``). Success with ``oracle`` far above
``own`` means the plan is what fails; ``oracle`` no better than ``own`` means the action expert does not
turn even a right plan into actions.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping

import numpy as np
import torch
from torch import Tensor

from traj2action import constants as C

TRAJECTORY_MODES = ("plan", "ground_truth", "noise")  # what the trajectory tokens are at each Euler step
NO_EXPERT = "variant {variant!r} has no trajectory expert, so there are no trajectory tokens or plans"


def sample_with_trajectory(
    policy,
    observation: Mapping,
    noise_action: Tensor,
    noise_trajectory: Tensor | None,
    mode: str = "plan",
    trajectory: Tensor | None = None,
    drop_prefix: bool = False,
    num_steps: int | None = None,
) -> dict[str, Tensor]:
    """Euler sampling from t = 1 to 0 through ``policy.velocity``, the trajectory tokens chosen by ``mode``.

    ``plan``: denoised together with the actions (what ``policy.sample`` does, without its prefix cache);
    ``ground_truth``: ``t * noise + (1 - t) * trajectory`` at every step (``trajectory`` normalised and
    padded, as :func:`normalised_targets` returns it); ``noise``: ``noise_trajectory`` at every step.
    With ``model.plan_positions`` the actions' position deltas are the plan's steps (``plan``, ``ground_truth``;
    ``noise`` has no plan and keeps the sampled ones).
    ``drop_prefix``: the action expert does not see the prefix (images, environment state, language).
    Returns unnormalised ``action`` (B, H, action_dim), and ``trajectory`` for ``plan``.
    """
    cfg, dev = policy.cfg, policy._device()
    if mode not in TRAJECTORY_MODES:
        raise ValueError(f"mode {mode!r} is not one of {TRAJECTORY_MODES}")
    if not cfg.has_trajectory_expert and (mode != "plan" or drop_prefix):
        raise ValueError(NO_EXPERT.format(variant=cfg.variant))
    if mode == "ground_truth" and trajectory is None:
        raise ValueError("mode 'ground_truth' needs the normalised trajectory")
    steps = num_steps or cfg.num_steps
    b = noise_action.shape[0]
    drop = torch.ones(b, dtype=torch.bool, device=dev) if drop_prefix else None
    x_act = noise_action.to(dev, torch.float32)
    x_traj = noise_trajectory.to(dev, torch.float32) if cfg.has_trajectory_expert else None
    if mode == "plan" and x_traj is not None:  # as ``sample`` starts its plan (model.trajectory_noise_scale)
        x_traj = x_traj * cfg.trajectory_noise_scale
    dt = -1.0 / steps
    for k in range(steps):
        tk = 1.0 + k * dt
        t = torch.full((b,), tk, device=dev)
        tau = policy.trajectory_time(t)[:, None, None] if cfg.has_trajectory_expert else None
        if mode == "ground_truth":
            x_traj = tau * noise_trajectory + (1 - tau) * trajectory
        elif mode == "noise":
            x_traj = noise_trajectory
        v_act, v_traj = policy.velocity(observation, x_act, x_traj, t, drop)
        x_act = x_act + dt * v_act.float()
        if mode == "plan" and x_traj is not None:
            x_traj = x_traj + policy._trajectory_step(t, dt) * v_traj.float()
    out = {"action": policy._unnorm(C.ACTION, x_act[..., : cfg.action_dim])}
    if mode != "noise" and x_traj is not None:  # the plan the actions were given (plan_positions executes it)
        plan = policy.trajectory_out(
            observation, (x_traj if mode == "plan" else trajectory)[..., : cfg.trajectory_dim]
        )
        out["action"] = policy.executed_action(observation, out["action"], plan)
        if mode == "plan":
            out["trajectory"] = plan
    return out


class _PlanPolicy:
    """Samples through :func:`sample_with_trajectory` in one trajectory mode."""

    mode = "plan"

    def __init__(self, policy):
        if not policy.cfg.has_trajectory_expert:
            raise ValueError(NO_EXPERT.format(variant=policy.cfg.variant))
        self.policy, self.cfg = policy, policy.cfg

    def eval(self):
        self.policy.eval()
        return self

    def _trajectory(self, observation, b: int, dev: torch.device) -> Tensor | None:
        """(B, H, max_trajectory_dim) normalised ground-truth trajectory, or None."""
        return None

    @torch.no_grad()
    def sample(self, observation, noise=None, num_steps=None, autocast_dtype=None, **_) -> dict[str, Tensor]:
        cfg, dev = self.cfg, self.policy._device()
        b = len(torch.as_tensor(observation[C.STATE]))
        if noise is None:  # the draw order of policy.sample: action, then trajectory
            noise = {
                "action": torch.randn(b, cfg.chunk, cfg.max_action_dim, device=dev),
                "trajectory": torch.randn(b, cfg.chunk, cfg.max_trajectory_dim, device=dev),
            }
        trajectory = self._trajectory(observation, b, dev)
        ctx = torch.autocast(dev.type, dtype=autocast_dtype) if autocast_dtype else contextlib.nullcontext()
        with ctx:
            return sample_with_trajectory(
                self.policy,
                observation,
                noise["action"],
                noise["trajectory"],
                self.mode,
                trajectory,
                num_steps=num_steps,
            )


class NoisePlanPolicy(_PlanPolicy):
    """The action expert sees pure-noise trajectory tokens at every step (teacher-forcing mode ``noise``)."""

    mode = "noise"


class OraclePlanPolicy(_PlanPolicy):
    """The action expert sees ``plan_fn()``'s plan (H, 3) (world frame, unnormalised: the scene's ground
    truth, :class:`traj2action.sim.oracle.OraclePlanner`) at its flow time; one scene per call. The reply's
    ``trajectory`` is that plan, so reports and plots show what the actions were given."""

    mode = "ground_truth"

    def __init__(self, policy, plan_fn: Callable[[], np.ndarray]):
        super().__init__(policy)
        self.plan_fn = plan_fn
        self._plan: Tensor | None = None

    def _trajectory(self, observation, b: int, dev: torch.device) -> Tensor:
        cfg = self.cfg
        if b != 1:
            raise ValueError(f"an oracle plan is one scene's: sample one observation at a time, got {b}")
        plan = torch.as_tensor(np.asarray(self.plan_fn(), np.float32), device=dev)
        if plan.shape != (cfg.chunk, cfg.trajectory_dim) or not torch.isfinite(plan).all():
            raise ValueError(
                f"oracle plan must be finite ({cfg.chunk}, {cfg.trajectory_dim}), got {plan.shape}"
            )
        self._plan = plan[None]  # (1, H, 3)
        norm = self.policy.trajectory_in(observation, self._plan)
        return torch.nn.functional.pad(norm, (0, cfg.max_trajectory_dim - cfg.trajectory_dim))

    def sample(self, observation, noise=None, num_steps=None, autocast_dtype=None, **kw) -> dict[str, Tensor]:
        out = super().sample(observation, noise, num_steps, autocast_dtype, **kw)
        return {**out, "trajectory": self._plan}
