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
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from traj2action import constants as C

PLANS = ("own", "noise", "oracle")
NO_EXPERT = "variant {variant!r} has no trajectory expert, so there are no trajectory tokens or plans"


class _PlanPolicy:
    """Samples through :func:`traj2action.eval.diagnose.sample_with_trajectory` in one trajectory mode."""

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
        from traj2action.eval.diagnose import sample_with_trajectory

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
