"""Stepping a network through episodes the way the Rust actor does (`Model::act`): `Actor` keeps,
for K environments, the memory window (the last W steps of each episode, newest at slot 0) or the
LSTM state, and clears an environment when its episode starts. `windows` builds the same windows
for recorded sequences in one go, for training or analysis.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from .parts import GRID_SIDE, Policy


class ActOutput(NamedTuple):
    """What `Actor.act` returns."""

    #: Policy logits [K, 9] (actions in `omt_torch.ACTIONS` order).
    logits: torch.Tensor
    #: State values [K].
    values: torch.Tensor
    #: Decoder attention over the memory slots [K, W] (slot 0 = now), when asked and available.
    attention: Optional[torch.Tensor] = None


class Actor:
    """Acting state of `envs` environments for `model`.

    `act(features [K, F], grids [K, 16, 16], targets [K, 300], episode_start [K] bool)` stores the step
    (after clearing the environments whose episode starts with it) and returns `ActOutput`. Runs
    without gradient unless `grad=True`; the module's train/eval mode decides dropout (eval = the
    deterministic policy the Rust learner recomputes).
    """

    def __init__(self, model: Policy, envs: int, device=None):
        if envs < 1:
            raise ValueError("envs must be at least 1")
        self.model = model
        self.envs = envs
        device = device or next((p.device for p in model.parameters()), torch.device("cpu"))
        self.device = device
        self.reset_all()

    def reset_all(self) -> None:
        """Empties every environment's memory (or LSTM state)."""
        k, f, w = self.envs, self.model.feature_dim, max(self.model.window, 1)
        if self.model.recurrent:
            self.state = self.model.initial_state(k, self.device)
        else:
            self.features = torch.zeros(k, w, f, device=self.device)
            self.grids = torch.zeros(k, w, GRID_SIDE, GRID_SIDE, device=self.device)
            self.pad = torch.ones(k, w, dtype=torch.bool, device=self.device)

    def reset(self, env: int) -> None:
        """Empties environment `env` (its episode ended)."""
        if self.model.recurrent:
            for s in self.state:
                s[:, env] = 0
        else:
            self.pad[env] = True

    def act(self, features, grids, targets, episode_start, need_weights: bool = False, grad: bool = False) -> ActOutput:
        starts = torch.as_tensor(episode_start, dtype=torch.bool, device=self.device).reshape(self.envs)
        features, grids, targets = (torch.as_tensor(x, dtype=torch.float32, device=self.device) for x in (features, grids, targets))
        if features.shape != (self.envs, self.model.feature_dim):
            raise ValueError(f"features have shape {tuple(features.shape)}, expected ({self.envs}, {self.model.feature_dim})")
        with torch.set_grad_enabled(grad):
            if self.model.recurrent:
                logits, values, self.state = self.model(
                    features[:, None], grids[:, None], targets[:, None], starts[:, None], self.state
                )
                return ActOutput(logits[:, 0], values[:, 0])
            self.pad[starts] = True
            self.features = torch.cat([features[:, None], self.features[:, :-1]], 1)
            self.grids = torch.cat([grids[:, None], self.grids[:, :-1]], 1)
            present = torch.zeros(self.envs, 1, dtype=torch.bool, device=self.device)
            self.pad = torch.cat([present, self.pad[:, :-1]], 1)
            if need_weights and self.model.has_attention:
                logits, values, attention = self.model(self.features, self.grids, targets, self.pad, need_weights=True)
                return ActOutput(logits, values, attention)
            logits, values = self.model(self.features, self.grids, targets, self.pad)
            return ActOutput(logits, values)


def windows(features: torch.Tensor, grids: torch.Tensor, episode_start: torch.Tensor, window: int):
    """The memory windows of every step of recorded sequences, as `Actor` would have seen them:
    `features [R, S, F]`, `grids [R, S, 16, 16]`, `episode_start [R, S]` bool (a sequence's first step
    should be flagged) -> `(features [R, S, W, F], grids [R, S, W, 16, 16], pad [R, S, W])`, slot k of
    step j being step j - k of the same episode (padding otherwise). Flatten the first two
    dimensions to feed a windowed network's `forward`."""
    r, s = features.shape[:2]
    starts = episode_start.to(torch.bool).clone()
    starts[:, 0] = True
    index = torch.arange(s, device=features.device).expand(r, s)
    begin = torch.cummax(torch.where(starts, index, torch.zeros_like(index)), dim=1).values
    k = torch.arange(window, device=features.device)
    src = index[..., None] - k  # [R, S, W]
    pad = src < begin[..., None]
    src = torch.where(pad, index[..., None], src)
    rows = torch.arange(r, device=features.device).view(r, 1, 1)
    return features[rows, src], grids[rows, src], pad
