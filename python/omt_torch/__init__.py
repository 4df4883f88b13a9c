"""PyTorch modules of omt's networks, for fine-tuning, analysis and visualisation.

    import omt_torch
    model, config = omt_torch.load("model.safetensors")   # from `omt-learner export`
    actor = omt_torch.Actor(model, envs=1)
    out = actor.act(features, grids, targets, episode_start)   # [1, F], [1, 16, 16], [1, 300], [True]
    out.logits, out.values                                      # [1, 9], [1]

Every kind of the Rust side is here (`KINDS`): omt and its five ablations (`Omt`), baseline,
baseline-lstm, sp, random. State_dict names equal the names of `omt-learner export`, so
`load` is a strict `load_state_dict`, and `save` writes a file the Rust `Model::load_weights` reads.
See python/README.md for the shapes of every input.
"""

from .actor import ActOutput, Actor, windows
from .baselines import Baseline, BaselineLstm, RandomPolicy
from .config import KINDS, OMT_KINDS, ModelConfig
from .io import build, load, read_metadata, save
from .omt import LAYOUTS, Omt
from .parts import ACTIONS, GRID_SIDE, NUM_ACTIONS, WORD_DIM, Policy, exponential_time, sinusoidal_encoding
from .sp import NUM_OBJECTS, ScenePrior

__all__ = [
    "ACTIONS", "GRID_SIDE", "KINDS", "LAYOUTS", "NUM_ACTIONS", "NUM_OBJECTS", "OMT_KINDS", "WORD_DIM",
    "ActOutput", "Actor", "Baseline", "BaselineLstm", "ModelConfig", "Omt", "Policy", "RandomPolicy",
    "ScenePrior", "build", "exponential_time", "load", "read_metadata", "save", "sinusoidal_encoding", "windows",
]
