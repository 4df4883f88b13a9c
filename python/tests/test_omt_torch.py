"""omt_torch against the Rust model: exported networks load and give the Rust logits and values step by
step, a window shorter than the memory is the same as a padded full one, and baseline-lstm carries its
state across calls as the Rust actor carries it across steps.

    .venv/bin/python -m pytest python/tests
"""
import pytest
import torch
from safetensors.torch import load_file

import omt_torch

# The Rust test's tolerance for tch against PyTorch on the same weights.
TOLERANCE = 1e-5
KINDS = ["sp", "baseline", "baseline-lstm", "omt", "omt-no-object-memory", "omt-no-scene-memory",
         "omt-no-scene", "omt-no-temporal-encoding", "omt-no-transformer"]
WINDOWED_TRANSFORMERS = ["omt", "omt-no-object-memory", "omt-no-scene-memory", "omt-no-scene",
                         "omt-no-temporal-encoding"]

torch.set_num_threads(1)


def network(exported, kind):
    model, config = omt_torch.load(str(exported / f"{kind}.safetensors"))
    return model, config, load_file(str(exported / f"{kind}.observations.safetensors"))


def test_every_kind_was_exported(exported):
    found = sorted(p.name.split(".")[0] for p in exported.glob("*.observations.safetensors"))
    assert found == sorted(KINDS)


@pytest.mark.parametrize("kind", KINDS)
def test_logits_and_values_are_the_rust_models(exported, kind):
    model, config, obs = network(exported, kind)
    assert model.kind == kind and config.kind == kind
    steps, envs = obs["starts"].shape
    actor = omt_torch.Actor(model, envs)
    for j in range(steps):
        out = actor.act(obs["features"][j], obs["grids"][j], obs["targets"][j], obs["starts"][j] > 0.5)
        assert (out.logits - obs["logits"][j]).abs().max().item() < TOLERANCE, f"step {j}"
        assert (out.values - obs["values"][j]).abs().max().item() < TOLERANCE, f"step {j}"
    # The outputs vary, so matching them is not matching a constant.
    assert obs["logits"].std().item() > 1e-4


@pytest.mark.parametrize("kind", WINDOWED_TRANSFORMERS)
def test_a_window_shorter_than_the_memory_is_a_padded_full_one(exported, kind):
    model, config, obs = network(exported, kind)
    memory = config.memory
    assert memory == model.window == 4
    # Environment 1 runs one episode from step 0: at step j its window holds j + 1 real steps.
    for j in range(memory - 1):
        f = obs["features"][: j + 1, 1].flip(0)[None]  # [1, j + 1, F], slot 0 = now
        g = obs["grids"][: j + 1, 1].flip(0)[None]
        t = obs["targets"][j, 1][None]
        with torch.no_grad():
            short, short_v = model(f, g, t, None)
            pad = torch.arange(memory)[None] > j
            full, full_v = model(torch.cat([f, f.new_zeros(1, memory - j - 1, f.shape[-1])], 1),
                                 torch.cat([g, g.new_zeros(1, memory - j - 1, 16, 16)], 1), t, pad)
        assert (short - obs["logits"][j, 1]).abs().max().item() < TOLERANCE, f"step {j}"
        assert (short_v - obs["values"][j, 1]).abs().max().item() < TOLERANCE, f"step {j}"
        assert (short - full).abs().max().item() < TOLERANCE and (short_v - full_v).abs().max().item() < TOLERANCE


def test_baseline_lstm_carries_its_state_across_calls(exported):
    model, _, obs = network(exported, "baseline-lstm")
    assert model.recurrent
    seq = lambda x: x.transpose(0, 1)  # [S, K, ...] -> [K, S, ...]
    f, g, starts = seq(obs["features"]), seq(obs["grids"]), seq(obs["starts"] > 0.5)
    expected = seq(obs["logits"])
    with torch.no_grad():
        whole, _, _ = model(f, g, None, starts, None)
        first, _, state = model(f[:, :4], g[:, :4], None, starts[:, :4], None)
        rest, _, _ = model(f[:, 4:], g[:, 4:], None, starts[:, 4:], state)
        fresh, _, _ = model(f[:, 4:], g[:, 4:], None, starts[:, 4:], None)
    assert (whole - expected).abs().max().item() < TOLERANCE
    assert (torch.cat([first, rest], 1) - expected).abs().max().item() < TOLERANCE
    # Environment 1's episode runs on past step 4: without the carried state its logits differ.
    assert (fresh[1] - expected[1, 4:]).abs().max().item() > 1e-3
