"""Building networks and moving their weights: `load` reads a file written by `omt-learner export`
(or by `save`), `save` writes one that the Rust side loads back (`Model::load_weights`), `build`
makes a fresh network of any kind.

An export is a safetensors file holding the network's state_dict (f32, PyTorch names) and the
metadata `omt.kind`, `omt.config` (the `[model]` config as JSON), `omt.feature_dim`, and the
provenance `omt.version`, `omt.updates`, `omt.frames`, `omt.source`.
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Union

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from .baselines import Baseline, BaselineLstm, RandomPolicy
from .config import OMT_KINDS, ModelConfig
from .omt import Omt
from .parts import Policy
from .sp import ScenePrior

ConfigLike = Union[ModelConfig, Mapping[str, Any], str]


def _config(config: ConfigLike) -> ModelConfig:
    if isinstance(config, ModelConfig):
        config.validate()
        return config
    if isinstance(config, str):
        return ModelConfig.from_dict({"kind": config})
    return ModelConfig.from_dict(dict(config))


def build(config: ConfigLike, feature_dim: int) -> Policy:
    """A fresh network of `config` (a ModelConfig, its dict, or just a kind name such as "omt") for
    `feature_dim`-d scene features, with PyTorch's default initialisation and the config's
    `policy_init_scale` and `value_init_scale`. A fresh sp has an empty graph: install one with `set_graph`."""
    config = _config(config)
    if feature_dim < 1:
        raise ValueError(f"feature_dim = {feature_dim}; pass the dataset's scene-feature size (1280 or 2048)")
    if config.kind in OMT_KINDS:
        model = Omt(config, feature_dim)
    else:
        model = {"random": RandomPolicy, "sp": ScenePrior, "baseline": Baseline, "baseline-lstm": BaselineLstm}[
            config.kind
        ](config, feature_dim)
    for scale, layer in ((config.policy_init_scale, "policy"), (config.value_init_scale, "value")):
        if scale != 1.0 and hasattr(model, layer):
            with torch.no_grad():
                getattr(model, layer).weight.mul_(scale)
                getattr(model, layer).bias.zero_()
    return model


def read_metadata(path: str) -> dict:
    """The metadata of a safetensors file."""
    with safe_open(path, "pt") as f:
        return dict(f.metadata() or {})


def load(path: str, device: Union[str, torch.device] = "cpu"):
    """`(module, config)` from an `omt-learner export` file: the network of the file's kind, config
    and feature size with its weights (every name and shape must match), in eval mode (dropout off;
    call `.train()` to fine-tune). The file's metadata is kept in `module.metadata`."""
    meta = read_metadata(path)
    if "omt.config" not in meta or "omt.feature_dim" not in meta:
        if "omt" in meta:
            raise ValueError(
                f"{path} is a training checkpoint (model/ and optim/ tensors), not an export: "
                f"run `omt-learner export --checkpoint {path} --out model.safetensors` and load that"
            )
        raise ValueError(f"{path} has no omt.config / omt.feature_dim metadata: write it with `omt-learner export`")
    config = ModelConfig.from_dict(json.loads(meta["omt.config"]))
    model = build(config, int(meta["omt.feature_dim"]))
    state = load_file(path)
    missing, unexpected = model.state_dict().keys() - state.keys(), state.keys() - model.state_dict().keys()
    if missing or unexpected:
        raise ValueError(
            f"{path} does not fit a {config.kind} network: missing {sorted(missing)}, unexpected {sorted(unexpected)}"
        )
    model.load_state_dict(state, strict=True)
    model.metadata = meta
    return model.to(device).eval(), config


def save(model: Policy, path: str, **metadata: str) -> None:
    """Writes `model`'s weights as an export file (f32, CPU), which `load` and the Rust
    `Model::load_weights` read back; `metadata` adds entries (values are strings)."""
    state = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    meta = {
        "omt.kind": model.kind,
        "omt.config": json.dumps(model.config.to_dict()),
        "omt.feature_dim": str(model.feature_dim),
        "omt.version": str(getattr(model, "metadata", {}).get("omt.version", "0")),
    }
    meta.update({k: str(v) for k, v in metadata.items()})
    save_file(state, path, metadata=meta)
