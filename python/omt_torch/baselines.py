"""The paper's baselines of Table I (Druon et al. 2020) and the Random row (Rust
`common/src/model/baseline.rs`): `Baseline` stacks the last 4 scene features with the current grid,
`BaselineLstm` feeds one frame and the grid into 3 LSTM layers whose state is carried across steps.
The target enters both only through the grid.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .parts import NUM_ACTIONS, BaselineGridEncoder, Policy

#: Width of the scene encoder, the merge layer and the head.
HIDDEN = 512


class Baseline(Policy):
    """Druon 2020: `scene` Linear(history x F -> 512) + ReLU on the stacked features (newest first,
    slots before the episode zeroed), `grid` encoder (16) of the current grid, `merge`
    Linear(528 -> 512) + ReLU, head 512.

    `forward(features [B, history, F], grids [B, history, 16, 16], targets [B, 300], pad [B, history])`
    -> `(logits [B, 9], values [B])`; only slot 0 of `grids` is read and `targets` is unused.
    """

    def __init__(self, config: ModelConfig, feature_dim: int):
        super().__init__(config, feature_dim)
        self.window = config.baseline_history
        self.scene = nn.Linear(config.baseline_history * feature_dim, HIDDEN)
        self.grid = BaselineGridEncoder()
        self.merge = nn.Linear(HIDDEN + BaselineGridEncoder.OUT, HIDDEN)
        self._make_head(HIDDEN, HIDDEN)

    def forward(self, features, grids, targets=None, pad=None):
        b, w = features.shape[:2]
        if w != self.window:
            raise ValueError(f"baseline stacks exactly baseline_history = {self.window} features, got {w}")
        keep = (~self._pad(pad, b, w, features.device)).unsqueeze(-1).to(features.dtype)
        v = torch.relu(self.scene((features * keep).reshape(b, -1)))
        o = self.grid(grids[:, 0])
        return self._heads(torch.relu(self.merge(torch.cat([v, o], 1))))


class BaselineLstm(Policy):
    """Baseline-LSTM: `scene` Linear(F -> 512) + ReLU, `grid` encoder (16), `merge` Linear(528 -> 512)
    + ReLU, `lstm` (nn.LSTM, 3 layers of 512, batch-first), head 512.

    `forward(features [B, S, F], grids [B, S, 16, 16], targets=None, episode_start [B, S] bool = None,
    state=None)` steps through S steps and returns `(logits [B, S, 9], values [B, S], (h, c))`, each of
    h and c `[layers, B, hidden]`; the state is zeroed before every step flagged in `episode_start`
    (and starts at zero when `state` is None).
    """

    window = 0
    recurrent = True

    def __init__(self, config: ModelConfig, feature_dim: int):
        super().__init__(config, feature_dim)
        self.scene = nn.Linear(feature_dim, HIDDEN)
        self.grid = BaselineGridEncoder()
        self.merge = nn.Linear(HIDDEN + BaselineGridEncoder.OUT, HIDDEN)
        self.lstm = nn.LSTM(HIDDEN, config.lstm_hidden, num_layers=config.lstm_layers, batch_first=True)
        self._make_head(config.lstm_hidden, HIDDEN)

    def initial_state(self, batch: int, device=None):
        """Zero `(h, c)`, each `[layers, batch, hidden]`."""
        shape = (self.config.lstm_layers, batch, self.config.lstm_hidden)
        return torch.zeros(shape, device=device), torch.zeros(shape, device=device)

    def embed(self, features: torch.Tensor, grids: torch.Tensor) -> torch.Tensor:
        """The LSTM input of steps: features [N, F], grids [N, 16, 16] -> [N, 512]."""
        v = torch.relu(self.scene(features))
        return torch.relu(self.merge(torch.cat([v, self.grid(grids)], 1)))

    def forward(self, features, grids, targets=None, episode_start=None, state=None):
        b, s = features.shape[:2]
        x = self.embed(features.reshape(b * s, -1), grids.reshape(b * s, 16, 16)).view(b, s, -1)
        h, c = state if state is not None else self.initial_state(b, features.device)
        logits, values = [], []
        for j in range(s):
            if episode_start is not None:
                keep = (~episode_start[:, j].to(torch.bool)).to(x.dtype).view(1, b, 1)
                h, c = h * keep, c * keep
            out, (h, c) = self.lstm(x[:, j : j + 1], (h, c))
            lg, v = self._heads(out[:, 0])
            logits.append(lg)
            values.append(v)
        return torch.stack(logits, 1), torch.stack(values, 1), (h, c)


class RandomPolicy(Policy):
    """The paper's Random row: uniform over the 9 actions (zero logits), value 0, no parameters.
    `forward(features [B, 1, F], ...)` -> `(zeros [B, 9], zeros [B])`."""

    def forward(self, features, grids=None, targets=None, pad=None):
        b = features.shape[0]
        return features.new_zeros(b, NUM_ACTIONS), features.new_zeros(b)
