"""The set-up of omt_torch's tests: networks exported by the real `omt-learner export` from checkpoints of
the Rust learner's own writer, with the Rust model's outputs on the same observations.

`tests/export_torch.rs` makes them (one checkpoint per network kind, memory 4, 3 environments stepped 9
times with episodes that restart); with OMT_TORCH_FIXTURES=DIR it keeps them in DIR. These tests use
OMT_TORCH_FIXTURES's folder when it holds them, and otherwise run that Rust test once into it (or into a
temporary folder when the variable is unset).
"""
import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def exported(tmp_path_factory):
    given = os.environ.get("OMT_TORCH_FIXTURES")
    folder = pathlib.Path(given) if given else tmp_path_factory.mktemp("exported")
    if any(folder.glob("*.observations.safetensors")):
        return folder
    test = ["cargo", "test", "--release", "-p", "omt-tests", "--test", "export_torch", "--",
            "every_kind_exports_and_pytorch_gives_the_same_outputs", "--exact"]
    done = subprocess.run(test, cwd=ROOT, env=dict(os.environ, OMT_TORCH_FIXTURES=str(folder)),
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.fail(f"{' '.join(test)} failed, so there is nothing to compare with:\n{done.stderr[-4000:]}")
    return folder
