"""The parts every network is assembled from (Rust `common/src/model/parts.rs`): the two grid
encoders, the temporal encodings, and `Policy`, the base class that owns the actor-critic head.

Shapes used throughout: B batch, W window slots (slot 0 is the current step, slot k the step k steps
ago), F scene-feature size, grids 16 x 16 (row-major [y][x]), target word vectors 300, 9 actions in
omt's order (`ACTIONS`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import ModelConfig

#: Width of word vectors and of the Transformer (`d_model`).
WORD_DIM = 300
#: Side of the object context grid.
GRID_SIDE = 16
#: The actions in policy-index order (the reference code's names).
ACTIONS = ("MoveAhead", "RotateRight", "RotateLeft", "MoveBack", "LookUp", "LookDown", "MoveRight", "MoveLeft", "Done")
#: Number of actions (the policy head's width).
NUM_ACTIONS = len(ACTIONS)


class OmtGridEncoder(nn.Module):
    """OMT's f_o: Conv(1->8, 3x3) -> Conv(8->16, 5x5) -> ReLU -> MaxPool 2, 400 values
    (no activation between the two convolutions, as the reference)."""

    #: Output width.
    OUT = 400

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 8, 3)
        self.conv2 = nn.Conv2d(8, 16, 5)

    def forward(self, grids: torch.Tensor) -> torch.Tensor:
        """grids [N, 16, 16] -> [N, 400]."""
        n = grids.shape[0]
        x = self.conv2(self.conv1(grids.reshape(n, 1, GRID_SIDE, GRID_SIDE)))
        return torch.max_pool2d(torch.relu(x), 2).reshape(n, self.OUT)


class BaselineGridEncoder(nn.Module):
    """The baselines' grid encoder: Conv(1->8, 3x3) ReLU MaxPool 2 -> Conv(8->16, 5x5) ReLU MaxPool 2,
    16 values."""

    #: Output width.
    OUT = 16

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 8, 3)
        self.conv2 = nn.Conv2d(8, 16, 5)

    def forward(self, grids: torch.Tensor) -> torch.Tensor:
        """grids [N, 16, 16] -> [N, 16]."""
        n = grids.shape[0]
        x = torch.max_pool2d(torch.relu(self.conv1(grids.reshape(n, 1, GRID_SIDE, GRID_SIDE))), 2)
        return torch.max_pool2d(torch.relu(self.conv2(x)), 2).reshape(n, self.OUT)


def sinusoidal_encoding(slots: int, d: int = WORD_DIM) -> torch.Tensor:
    """Vaswani's encoding of slot indices `0..slots`, [slots, d]:
    pe[s, 2i] = sin(s / 10000^(2i/d)), pe[s, 2i+1] = cos(s / 10000^(2i/d)) (computed in float64)."""
    pe = torch.zeros(slots, d, dtype=torch.float64)
    for s in range(slots):
        for i in range(d):
            angle = s / 10000 ** ((i // 2 * 2) / d)
            pe[s, i] = math.sin(angle) if i % 2 == 0 else math.cos(angle)
    return pe.float()


def exponential_time(slots: int) -> torch.Tensor:
    """SMT's time feature of slots `0..slots` (s steps ago): exp(-s / 100), [slots]."""
    return torch.exp(-torch.arange(slots, dtype=torch.float64) / 100.0).float()


class FeatureNorm(nn.Module):
    """`model.feature_norm`: (x - mean) / std per scene-feature dimension, with the buffers `mean` and
    `std` `[F]` (the training rooms' statistics, set by the Rust learner; ones and zeros when fresh)."""

    def __init__(self, feature_dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(feature_dim))
        self.register_buffer("std", torch.ones(feature_dim))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return (features - self.mean) / self.std


class Policy(nn.Module):
    """Base of every omt network: knows its config, its feature size and how many window slots its
    `forward` reads, and owns the actor-critic head `head` (Linear + ReLU), `policy` (-> 9 logits)
    and `value` (-> 1), whose names sit at the top of the state_dict as in the Rust model.

    Windowed networks (every kind but baseline-lstm) take
    `forward(features [B, W, F], grids [B, W, 16, 16], targets [B, 300], pad [B, W] or None)` and
    return `(logits [B, 9], values [B])`; `pad` is True for slots before the episode's first step.
    `omt_torch.Actor` steps any network through episodes the way the Rust actor does.
    """

    #: Slots a forward call reads (W); 0 for the recurrent baseline-lstm.
    window: int = 1
    #: Whether the network carries an LSTM state instead of reading a window.
    recurrent: bool = False

    def __init__(self, config: ModelConfig, feature_dim: int):
        super().__init__()
        self.config = config
        self.kind = config.kind
        self.feature_dim = int(feature_dim)
        if getattr(config, "feature_norm", False):
            self.feature_norm = FeatureNorm(self.feature_dim)
            # `forward`'s first argument is always the scene features.
            self.register_forward_pre_hook(lambda module, args: (module.feature_norm(args[0]), *args[1:]))

    def _make_head(self, inputs: int, hidden: int) -> None:
        self.head = nn.Linear(inputs, hidden)
        self.policy = nn.Linear(hidden, NUM_ACTIONS)
        self.value = nn.Linear(hidden, 1)

    def _heads(self, x: torch.Tensor):
        h = torch.relu(self.head(x))
        # The hidden ReLU activations of the last forward, for dead-unit plots.
        self.last_hidden = h.detach()
        return self.policy(h), self.value(h)[:, 0]

    @property
    def has_attention(self) -> bool:
        """Whether `forward(..., need_weights=True)` returns attention over memory slots."""
        return False

    @staticmethod
    def _pad(pad, b: int, w: int, device) -> torch.Tensor:
        if pad is None:
            return torch.zeros(b, w, dtype=torch.bool, device=device)
        return pad.to(torch.bool)

    def extra_repr(self) -> str:
        return f"kind={self.kind}, feature_dim={self.feature_dim}, window={self.window}"
