"""The Object Memory Transformer (paper Sec. III-B) and its five ablations of Table II as one
module whose parts are switched by the kind (Rust `common/src/model/omt.rs`).

| kind                      | memory holds  | joins at the head  | temporal       | core        |
|---------------------------|---------------|--------------------|----------------|-------------|
| omt                       | scene + grid  | -                  | sinusoidal     | Transformer |
| omt-no-object-memory      | scene         | f_o(current grid)  | sinusoidal     | Transformer |
| omt-no-scene-memory       | grid          | f_v(current scene) | sinusoidal     | Transformer |
| omt-no-scene              | grid          | -                  | sinusoidal     | Transformer |
| omt-no-temporal-encoding  | scene + grid  | -                  | exp(-s/100)    | Transformer |
| omt-no-transformer        | scene + grid  | -                  | sinusoidal     | 2 FC + ReLU |
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .config import ModelConfig
from .parts import WORD_DIM, OmtGridEncoder, Policy, exponential_time, sinusoidal_encoding

#: Width of f_v's output.
SCENE_OUT = 512


class Layout(NamedTuple):
    """Which parts an OMT variant has."""

    scene_in_memory: bool
    grid_in_memory: bool
    scene_at_head: bool
    grid_at_head: bool
    #: "sinusoidal" (added to the slot embedding) or "exponential" (one more f_m input, SMT).
    temporal: str
    #: "transformer" or "mlp".
    core: str


_FULL = Layout(True, True, False, False, "sinusoidal", "transformer")

#: The layout of every OMT kind.
LAYOUTS = {
    "omt": _FULL,
    "omt-no-object-memory": _FULL._replace(grid_in_memory=False, grid_at_head=True),
    "omt-no-scene-memory": _FULL._replace(scene_in_memory=False, scene_at_head=True),
    "omt-no-scene": _FULL._replace(scene_in_memory=False),
    "omt-no-temporal-encoding": _FULL._replace(temporal="exponential"),
    "omt-no-transformer": _FULL._replace(core="mlp"),
}


class Omt(Policy):
    """OMT or one of its ablations; state_dict names are those of `omt-learner export`
    (`f_v.*`, `f_o.conv1.*`, `f_m.*`, `transformer.encoder.layers.0.self_attn.in_proj_weight`, ...,
    or `core.fc1.*` without a Transformer, then `head.*`, `policy.*`, `value.*`).

    `forward(features [B, W, F], grids [B, W, 16, 16], targets [B, 300], pad [B, W] bool = None,
    need_weights=False)` with W <= memory (exactly memory for omt-no-transformer) returns
    `(logits [B, 9], values [B])`, plus the last decoder layer's attention over the slots averaged over
    heads `[B, W]` when `need_weights` (networks with a Transformer). Slot 0 is the current step; the
    parts that join at the head read slot 0.
    """

    def __init__(self, config: ModelConfig, feature_dim: int):
        super().__init__(config, feature_dim)
        if config.kind not in LAYOUTS:
            raise ValueError(f"{config.kind!r} is not an OMT kind; use one of {', '.join(LAYOUTS)}")
        self.layout = layout = LAYOUTS[config.kind]
        self.window = t = config.memory
        if layout.scene_in_memory or layout.scene_at_head:
            self.f_v = nn.Linear(feature_dim, SCENE_OUT)
        if layout.grid_in_memory or layout.grid_at_head:
            self.f_o = OmtGridEncoder()
        content = SCENE_OUT * layout.scene_in_memory + OmtGridEncoder.OUT * layout.grid_in_memory
        exponential = layout.temporal == "exponential"
        self.f_m = nn.Linear(content + int(exponential), WORD_DIM)
        time = exponential_time(t) if exponential else sinusoidal_encoding(t)
        self.register_buffer("time", time, persistent=False)
        if layout.core == "transformer":
            self.transformer = nn.Transformer(
                d_model=WORD_DIM,
                nhead=config.heads,
                num_encoder_layers=config.encoder_layers,
                num_decoder_layers=config.decoder_layers,
                dim_feedforward=config.feedforward,
                dropout=config.dropout,
                batch_first=True,
            )
        else:
            self.core = nn.ModuleDict(
                {"fc1": nn.Linear(t * WORD_DIM + WORD_DIM, WORD_DIM), "fc2": nn.Linear(WORD_DIM, WORD_DIM)}
            )
        head_in = WORD_DIM + OmtGridEncoder.OUT * layout.grid_at_head + SCENE_OUT * layout.scene_at_head
        self._make_head(head_in, WORD_DIM)

    @property
    def has_attention(self) -> bool:
        return self.layout.core == "transformer" and self.config.decoder_layers > 0

    def slot_embeddings(self, features: torch.Tensor, grids: torch.Tensor) -> torch.Tensor:
        """The memory's slot inputs to the core, [B, W, 300]: f_m of each slot's scene and grid
        encodings with its temporal encoding (padding slots are computed too; the core masks them)."""
        b, w = grids.shape[:2]
        parts = []
        if self.layout.scene_in_memory:
            parts.append(torch.relu(self.f_v(features)))
        if self.layout.grid_in_memory:
            parts.append(self.f_o(grids.reshape(b * w, 16, 16)).reshape(b, w, OmtGridEncoder.OUT))
        x = torch.cat(parts, -1)
        if self.layout.temporal == "sinusoidal":
            return torch.relu(self.f_m(x)) + self.time[:w]
        time = self.time[:w].view(1, w, 1).expand(b, w, 1)
        return torch.relu(self.f_m(torch.cat([x, time], -1)))

    def forward(self, features, grids, targets, pad=None, need_weights: bool = False):
        b, w = grids.shape[:2]
        pad = self._pad(pad, b, w, grids.device)
        m = self.slot_embeddings(features, grids)
        attention = None
        if self.layout.core == "transformer":
            out, attention = self._transformer(m, targets, pad, need_weights and self.has_attention)
        else:
            if w != self.window:
                raise ValueError(f"omt-no-transformer reads exactly memory = {self.window} slots, got {w}")
            keep = (~pad).unsqueeze(-1).to(m.dtype)
            flat = (m * keep).reshape(b, w * WORD_DIM)
            h = torch.relu(self.core["fc1"](torch.cat([flat, targets], 1)))
            out = torch.relu(self.core["fc2"](h))
        parts = [out]
        if self.layout.grid_at_head:
            parts.append(self.f_o(grids[:, 0]))
        if self.layout.scene_at_head:
            parts.append(torch.relu(self.f_v(features[:, 0])))
        logits, values = self._heads(torch.cat(parts, 1))
        if need_weights:
            return logits, values, attention
        return logits, values

    def _transformer(self, m, targets, pad, need_weights: bool):
        """Decoder output [B, 300] and, if asked, the last decoder layer's source attention [B, W]."""
        if not need_weights:
            out = self.transformer(m, targets[:, None], src_key_padding_mask=pad, memory_key_padding_mask=pad)
            return out[:, 0], None
        # nn.TransformerDecoderLayer asks its attention for no weights: catch the attention's inputs and
        # ask again (the weights are taken before dropout, as the Rust model does).
        attn = self.transformer.decoder.layers[-1].multihead_attn
        seen = {}

        def catch(module, args, kwargs):
            seen["query"], seen["key"] = args[0], args[1]
            seen["mask"] = kwargs.get("key_padding_mask")

        handle = attn.register_forward_pre_hook(catch, with_kwargs=True)
        try:
            out = self.transformer(m, targets[:, None], src_key_padding_mask=pad, memory_key_padding_mask=pad)
        finally:
            handle.remove()
        _, weights = attn(
            seen["query"], seen["key"], seen["key"], key_padding_mask=seen["mask"],
            need_weights=True, average_attn_weights=True,
        )
        return out[:, 0], weights[:, 0]
