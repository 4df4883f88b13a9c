"""The Python half of tests/export_torch.rs: loads every `omt-learner export` file with omt_torch,
steps the observations the Rust model acted on through omt_torch.Actor (and through the batched
omt_torch.windows path), and prints the largest differences as JSON; saves each network again
with omt_torch.save for the Rust side to load back.

Usage: python tests/export_torch.py DIR CHECKPOINT KIND...   (DIR holds KIND.safetensors and
KIND.observations.safetensors; CHECKPOINT is a training checkpoint, which load must refuse)
"""

import json
import os
import sys
import warnings

import torch
from safetensors.torch import load_file

import omt_torch

warnings.filterwarnings("ignore", message="enable_nested_tensor")
torch.set_num_threads(1)


def check(directory, kind):
    model, config = omt_torch.load(os.path.join(directory, f"{kind}.safetensors"))
    assert config.kind == kind and model.kind == kind, (config.kind, kind)
    obs = load_file(os.path.join(directory, f"{kind}.observations.safetensors"))
    steps, envs = obs["features"].shape[:2]
    starts = obs["starts"] > 0.5
    actor = omt_torch.Actor(model, envs)
    logits, values, attention = [], [], []
    for j in range(steps):
        out = actor.act(obs["features"][j], obs["grids"][j], obs["targets"][j], starts[j], need_weights=True)
        logits.append(out.logits)
        values.append(out.values)
        if out.attention is not None:
            attention.append(out.attention)
    logits, values = torch.stack(logits), torch.stack(values)
    report = {
        "logits": (logits - obs["logits"]).abs().max().item(),
        "values": (values - obs["values"]).abs().max().item(),
        "tensors": len(model.state_dict()),
    }
    if "attention" in obs:
        report["attention"] = (torch.stack(attention) - obs["attention"]).abs().max().item()
    if not model.recurrent:
        # All steps at once, from windows gathered per episode: what a fine-tuning loop feeds.
        seq = lambda x: x.transpose(0, 1)  # [S, K, ...] -> [K, S, ...]
        f, g, pad = omt_torch.windows(seq(obs["features"]), seq(obs["grids"]), seq(starts), model.window)
        t = seq(obs["targets"]).reshape(envs * steps, -1)
        with torch.no_grad():
            lg, _ = model(f.flatten(0, 1), g.flatten(0, 1), t, pad.flatten(0, 1))
        report["windows"] = (lg.view(envs, steps, -1).transpose(0, 1) - obs["logits"]).abs().max().item()
    omt_torch.save(model, os.path.join(directory, f"{kind}.resaved.safetensors"))
    return report


def main():
    directory, checkpoint, kinds = sys.argv[1], sys.argv[2], sys.argv[3:]
    results = {kind: check(directory, kind) for kind in kinds}
    try:
        omt_torch.load(checkpoint)
        results["checkpoint_refused"] = None
    except ValueError as e:
        results["checkpoint_refused"] = str(e)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
