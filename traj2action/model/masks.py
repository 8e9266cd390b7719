"""The block attention mask of docs/model.md, as data.

Tokens carry a block id; ``BLOCK_TABLE[row, col]`` says whether a row block may attend a column block.
Padding columns are masked everywhere; every token keeps its own diagonal so a padding row never has an
empty softmax (its output is never read).
"""

from __future__ import annotations

import torch
from torch import Tensor

P, S_TRAJ, T, S, A = range(5)  # prefix, trajectory state, trajectory, robot state, action
BLOCK_NAMES = ("P", "S'", "T", "S", "A")

# Row attends column, in the order P, S', T, S, A.
BLOCK_TABLE = torch.tensor(
    [
        [1, 0, 0, 0, 0],
        [1, 1, 0, 0, 0],
        [1, 1, 1, 0, 0],
        [1, 0, 1, 1, 0],
        [1, 0, 1, 1, 1],
    ],
    dtype=torch.bool,
)


def block_table(
    robot_state_attends_trajectory_state: bool = False,
    action_attends_trajectory_state: bool = False,
    action_attends_trajectory: bool = True,
    action_attends_prefix: bool = True,
) -> Tensor:
    """(5, 5) bool. The first two options reproduce the public implementation, where S and A also see S';
    the third, off, is a control: S and A never see T, so the action expert is blind to the plan; the
    fourth, off, a study: S and A never see P, so the scene reaches the actions only through T."""
    table = BLOCK_TABLE.clone()
    table[S, S_TRAJ] = robot_state_attends_trajectory_state
    table[A, S_TRAJ] = action_attends_trajectory_state
    table[S, T] = table[A, T] = action_attends_trajectory
    table[S, P] = table[A, P] = action_attends_prefix
    return table


def attention_mask(blocks: Tensor, valid: Tensor, table: Tensor, drop_prefix: Tensor | None = None) -> Tensor:
    """Build the (B, L, L) bool mask.

    blocks: (L,) long block ids; valid: (B, L) bool, False for padding tokens;
    drop_prefix: (B,) bool, True where the S and A rows lose P (the training-time random mask).
    """
    allowed = table[blocks[:, None], blocks[None, :]][None] & valid[:, None, :]  # (B, L, L)
    if drop_prefix is not None:
        action_rows = (blocks == S) | (blocks == A)
        cut = action_rows[:, None] & (blocks == P)[None, :]  # (L, L)
        allowed = allowed & ~(cut[None] & drop_prefix[:, None, None])
    eye = torch.eye(blocks.shape[0], dtype=torch.bool, device=blocks.device)
    return allowed | eye[None]


def positions(valid: Tensor) -> Tensor:
    """Rotary positions: index among the valid tokens. valid (B, L) -> (B, L) long."""
    return torch.cumsum(valid.long(), dim=1) - 1
