"""The `[model]` config of omt (Rust `omt_common::model::ModelConfig`), as an export file carries it.

Field names, meanings and defaults are the Rust ones (the paper's OMT-32); an export's `omt.config`
metadata is this dataclass as JSON.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

#: Every network kind, in the order of the paper's tables.
KINDS = (
    "random",
    "sp",
    "baseline",
    "baseline-lstm",
    "omt",
    "omt-no-object-memory",
    "omt-no-scene-memory",
    "omt-no-scene",
    "omt-no-temporal-encoding",
    "omt-no-transformer",
)

#: The OMT variants (one network with parts switched by the kind).
OMT_KINDS = KINDS[4:]


@dataclass
class ModelConfig:
    """Which network and its sizes; the defaults are the paper's (OMT-32)."""

    #: Network kind, one of `KINDS`.
    kind: str = "omt"
    #: Object-Scene Memory length T of omt and its ablations (paper: 4, 16 or 32).
    memory: int = 32
    #: Transformer attention heads (must divide 300).
    heads: int = 5
    #: Transformer feed-forward width.
    feedforward: int = 300
    #: Transformer encoder layers.
    encoder_layers: int = 1
    #: Transformer decoder layers.
    decoder_layers: int = 1
    #: Transformer dropout.
    dropout: float = 0.1
    #: Scene features stacked by `baseline`.
    baseline_history: int = 4
    #: LSTM layers of `baseline-lstm`.
    lstm_layers: int = 3
    #: LSTM width of `baseline-lstm`.
    lstm_hidden: int = 512
    #: GCN hidden width of `sp`.
    gcn_hidden: int = 256
    #: How the Rust side draws fresh weights ("pytorch" or "kaiming"); PyTorch modules built here
    #: always start from PyTorch's defaults.
    init: str = "pytorch"
    #: Factor on a fresh policy layer's weights (its bias zeroed when not 1).
    policy_init_scale: float = 1.0
    #: Factor on a fresh value layer's weights (its bias zeroed when not 1).
    value_init_scale: float = 1.0
    #: Normalise scene features per dimension, (x - mean) / std, before the network; the statistics are
    #: the buffers `feature_norm.mean` and `feature_norm.std` of the state_dict.
    feature_norm: bool = False
    #: Fields this version does not know (kept, and written back by `to_dict`).
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        """A config from the Rust JSON (unknown fields go to `extra`)."""
        known = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        config = cls(**{k: v for k, v in d.items() if k in known})
        config.extra = {k: v for k, v in d.items() if k not in known}
        config.validate()
        return config

    def to_dict(self) -> dict:
        """The config as the Rust side reads it."""
        d = dataclasses.asdict(self)
        extra = d.pop("extra")
        d.update(extra)
        return d

    def validate(self) -> None:
        """Raises ValueError naming the field at fault."""
        if self.kind not in KINDS:
            raise ValueError(f"unknown model kind {self.kind!r}; use one of {', '.join(KINDS)}")
        for name in ("memory", "heads", "feedforward", "baseline_history", "lstm_layers", "lstm_hidden", "gcn_hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} is {getattr(self, name)}; it must be at least 1")
        if 300 % self.heads:
            raise ValueError(f"heads = {self.heads} does not divide d_model 300; use 5 (the paper), 3, 4, 6 or 10")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout = {self.dropout} is outside [0, 1)")
