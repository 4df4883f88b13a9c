"""Scene Prior (Yang et al. 2018, the paper's "SP"; Rust `common/src/model/sp.rs`): a graph
convolutional network over the 147 objects, driven by the current frame.

Node input: the object's word vector (300) and one per-object score `sigmoid(node_score(F -> 147))`
of the current scene feature. Three GCN layers `H' = A_hat H W` (ReLU between), 301 -> hidden ->
hidden -> 1, give one value per object; the 147 values go through `graph` Linear(147 -> 512) + ReLU
and join the scene (512) and target (512) embeddings in `merge` Linear(1536 -> 512) + ReLU.
The graph (`gcn.adjacency` [147, 147], `gcn.node_vectors` [147, 300]) is stored with the weights as
buffers, so an exported file carries the learner's graph.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .parts import WORD_DIM, Policy

#: Objects in omt's vocabulary (graph nodes).
NUM_OBJECTS = 147
HIDDEN = 512


class Gcn(nn.Module):
    """The GCN: `layers.{0,1,2}` and the graph buffers `adjacency`, `node_vectors`."""

    def __init__(self, hidden: int):
        super().__init__()
        dims = [(WORD_DIM + 1, hidden), (hidden, hidden), (hidden, 1)]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in dims)
        self.register_buffer("adjacency", torch.zeros(NUM_OBJECTS, NUM_OBJECTS))
        self.register_buffer("node_vectors", torch.zeros(NUM_OBJECTS, WORD_DIM))

    def forward(self, scores: torch.Tensor) -> torch.Tensor:
        """Per-object scores [B, 147] -> node outputs [B, 147]."""
        b = scores.shape[0]
        words = self.node_vectors.unsqueeze(0).expand(b, NUM_OBJECTS, WORD_DIM)
        x = torch.cat([words, scores.unsqueeze(-1)], 2)
        for i, layer in enumerate(self.layers):
            x = self.adjacency @ layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x.reshape(b, NUM_OBJECTS)


class ScenePrior(Policy):
    """The Scene Prior network. `forward(features [B, 1, F], grids, targets [B, 300], pad=None)` ->
    `(logits [B, 9], values [B])` (only the current step is read; grids are unused).
    `set_graph(adjacency, node_vectors)` installs a graph for a fresh network."""

    def __init__(self, config: ModelConfig, feature_dim: int):
        super().__init__(config, feature_dim)
        self.scene = nn.Linear(feature_dim, HIDDEN)
        self.target = nn.Linear(WORD_DIM, HIDDEN)
        self.node_score = nn.Linear(feature_dim, NUM_OBJECTS)
        self.gcn = Gcn(config.gcn_hidden)
        self.graph = nn.Linear(NUM_OBJECTS, HIDDEN)
        self.merge = nn.Linear(3 * HIDDEN, HIDDEN)
        self._make_head(HIDDEN, HIDDEN)

    @torch.no_grad()
    def set_graph(self, adjacency: torch.Tensor, node_vectors: torch.Tensor) -> None:
        """Normalised adjacency `D^-1/2 (A + I) D^-1/2` [147, 147] and node word vectors [147, 300]."""
        self.gcn.adjacency.copy_(adjacency)
        self.gcn.node_vectors.copy_(node_vectors)

    def forward(self, features, grids=None, targets=None, pad=None):
        f = features[:, 0] if features.dim() == 3 else features
        x = self.gcn(torch.sigmoid(self.node_score(f)))
        graph = torch.relu(self.graph(x))
        v = torch.relu(self.scene(f))
        t = torch.relu(self.target(targets))
        return self._heads(torch.relu(self.merge(torch.cat([v, t, graph], 1))))
