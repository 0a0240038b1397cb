"""Embedding mask and pose regression head (spec architecture.md §6, paper eq. 9-11).

M = softmax over the valid points (per channel) of MLP([F1, E]); the pose comes from Σ M ⊙ E through
FC 64→256, dropout 0.5, then FC 256→4 (q, normalised) and FC 256→3 (t). The FC layers have no BN and no activation;
dropout is drawn independently for the q branch and the t branch.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dvlo.geometry import quat_normalize


def masked_grid_softmax(logits: Tensor, valid: Tensor) -> Tensor:
    """Softmax of `[B, C, H, W]` over the valid pixels `[B, H, W]`, per channel; all zeros when none is valid."""
    B, C, H, W = logits.shape
    ok = valid.reshape(B, 1, H * W)
    x = logits.reshape(B, C, H * W).masked_fill(~ok, torch.finfo(logits.dtype).min)  # finite fill: no 0/0
    return (x.softmax(-1) * ok.to(x.dtype)).view(B, C, H, W)


def weighted_embedding(embedding: Tensor, mask_logits: Tensor, valid: Tensor) -> Tensor:
    """Σ over valid pixels of softmax(M) ⊙ E: `[B, C, H, W]` -> `[B, C]`."""
    return (masked_grid_softmax(mask_logits, valid) * embedding).sum((2, 3))


class PoseHead(nn.Module):
    """`[B, C]` pooled embedding -> (q `[B, 4]` unit, t `[B, 3]`)."""

    def __init__(self, in_ch: int = 64, hidden: int = 256, dropout: float = 0.5, init: str = "identity"):
        super().__init__()
        self.fc = nn.Linear(in_ch, hidden)
        self.drop_q = nn.Dropout(dropout)  # two modules: independent masks for the two branches (§6.4)
        self.drop_t = nn.Dropout(dropout)
        self.fc_q = nn.Linear(hidden, 4)
        self.fc_t = nn.Linear(hidden, 3)
        if init not in ("identity", "default"):
            raise ValueError(f"unknown pose head init {init!r}; expected 'identity' or 'default'")
        if init == "default":  # PyTorch's Linear init, as the public code
            return
        # Our choice (the spec is silent): start at the identity pose, so the first warps of an untrained network
        # are small. Small output weights plus q-bias (1, 0, 0, 0); gradients still reach every weight.
        for fc in (self.fc_q, self.fc_t):
            nn.init.normal_(fc.weight, std=0.01)
            nn.init.zeros_(fc.bias)
        with torch.no_grad():
            self.fc_q.bias[0] = 1.0

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        h = self.fc(x)  # [B, 256]
        q = quat_normalize(self.fc_q(self.drop_q(h)))  # [B, 4]
        t = self.fc_t(self.drop_t(h))  # [B, 3]
        return q, t


__all__ = ["PoseHead", "masked_grid_softmax", "weighted_embedding"]
