//! Scene Prior (Yang et al. 2018, the paper's "SP"): a graph convolutional network over the 147
//! objects whose edges are relations seen in the training scenes, driven by the current frame.
//!
//! Node input (our choice, documented in `docs/models.md`): the object's word vector (300) and one
//! per-object score predicted from the current scene feature (`sigmoid(Linear(F -> 147))`), standing
//! in for Yang's per-class image scores, which our observations do not carry. Three GCN layers
//! `H' = A_hat H W` (ReLU between), 301 -> hidden -> hidden -> 1, give one value per object; the
//! 147 values are mapped to 512 and joined with the scene (512) and target (512) embeddings.
//!
//! The graph (normalised adjacency and node vectors) is a constructor input and is stored as
//! non-trainable variables (`gcn.adjacency`, `gcn.node_vectors`), so it travels with the weights
//! and an actor runs the learner's graph.

use tch::nn;
use tch::Tensor;

use super::parts::{Head, SceneEncoder};
use super::precision::{like, linear};
use super::{ModelConfig, ModelError};
use crate::dims::shape::WORD_DIM;
use crate::objects::{ObjectId, NUM_OBJECTS};

const HIDDEN: i64 = 512;

/// The object-relation graph: `A_hat = D^-1/2 (A + I) D^-1/2` and the objects' word vectors.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneGraph {
    /// Normalised adjacency, `[147 x 147]` row-major.
    pub adjacency: Vec<f32>,
    /// Word vector of each object, `[147 x 300]` row-major (the dataset's `object_vector`).
    pub node_vectors: Vec<f32>,
}

impl SceneGraph {
    /// The graph of undirected `relations` (pairs of object ids, e.g. "A stands on B" or "A and B
    /// appear in one training scene"; duplicates count once) with self-loops, symmetrically
    /// normalised (Kipf and Welling 2017), and `node_vectors [147 x 300]`.
    pub fn from_relations(
        relations: &[(ObjectId, ObjectId)],
        node_vectors: &[f32],
    ) -> Result<Self, ModelError> {
        let n = NUM_OBJECTS;
        if node_vectors.len() != n * WORD_DIM as usize {
            return Err(ModelError::Input {
                input: "scene graph node_vectors".into(),
                reason: format!(
                    "has {} values, expected 147 x 300 = {}",
                    node_vectors.len(),
                    n * WORD_DIM as usize
                ),
            });
        }
        let mut a = vec![0f64; n * n];
        for i in 0..n {
            a[i * n + i] = 1.0;
        }
        for &(x, y) in relations {
            let (x, y) = (x as usize, y as usize);
            if x >= n || y >= n {
                return Err(ModelError::Input {
                    input: "scene graph relations".into(),
                    reason: format!(
                        "pair ({x}, {y}) names an object id over 146; use omt_common::objects ids"
                    ),
                });
            }
            a[x * n + y] = 1.0;
            a[y * n + x] = 1.0;
        }
        let degree: Vec<f64> = (0..n).map(|i| a[i * n..(i + 1) * n].iter().sum()).collect();
        let adjacency = (0..n * n).map(|k| (a[k] / (degree[k / n] * degree[k % n]).sqrt()) as f32).collect();
        Ok(SceneGraph { adjacency, node_vectors: node_vectors.to_vec() })
    }
}

/// The Scene Prior network.
#[derive(Debug)]
pub struct ScenePrior {
    scene: SceneEncoder,
    target: nn::Linear,
    node_score: nn::Linear,
    gcn: Vec<nn::Linear>,
    adjacency: Tensor,
    node_vectors: Tensor,
    graph: nn::Linear,
    merge: nn::Linear,
    pub(crate) head: Head,
}

impl ScenePrior {
    /// Variables under `p`: `scene.*`, `target.*`, `node_score.*`, `gcn.layers.{0,1,2}.*`,
    /// `gcn.adjacency`, `gcn.node_vectors` (not trained), `graph.*`, `merge.*`, `head.*`,
    /// `policy.*`, `value.*`.
    pub fn new(p: &nn::Path, config: &ModelConfig, feature_dim: i64, graph: &SceneGraph) -> Self {
        let n = NUM_OBJECTS as i64;
        let h = config.gcn_hidden as i64;
        let g = p / "gcn";
        let dims = [(WORD_DIM + 1, h), (h, h), (h, 1)];
        let gcn = dims
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| nn::linear(&g / "layers" / i.to_string(), a, b, Default::default()))
            .collect();
        let adjacency = g.zeros_no_train("adjacency", &[n, n]);
        let node_vectors = g.zeros_no_train("node_vectors", &[n, WORD_DIM]);
        tch::no_grad(|| {
            adjacency.shallow_clone().copy_(&Tensor::from_slice(&graph.adjacency).view([n, n]));
            node_vectors.shallow_clone().copy_(&Tensor::from_slice(&graph.node_vectors).view([n, WORD_DIM]));
        });
        ScenePrior {
            scene: SceneEncoder::new(p / "scene", feature_dim, HIDDEN),
            target: nn::linear(p / "target", WORD_DIM, HIDDEN, Default::default()),
            node_score: nn::linear(p / "node_score", feature_dim, n, Default::default()),
            gcn,
            adjacency,
            node_vectors,
            graph: nn::linear(p / "graph", n, HIDDEN, Default::default()),
            merge: nn::linear(p / "merge", 3 * HIDDEN, HIDDEN, Default::default()),
            head: Head::new(p, HIDDEN, HIDDEN),
        }
    }

    /// `features [B, F]`, `targets [B, 300]` -> logits `[B, 9]`, value `[B]`.
    pub fn forward(&self, features: &Tensor, targets: &Tensor) -> (Tensor, Tensor) {
        let b = features.size()[0];
        let n = NUM_OBJECTS as i64;
        let score = linear(&self.node_score, features).sigmoid().unsqueeze(-1);
        let words = like(&self.node_vectors, features).unsqueeze(0).expand([b, n, WORD_DIM], false);
        let mut x = Tensor::cat(&[words, score], 2);
        let adjacency = like(&self.adjacency, features);
        let last = self.gcn.len() - 1;
        for (i, layer) in self.gcn.iter().enumerate() {
            x = adjacency.matmul(&linear(layer, &x));
            if i < last {
                x = x.relu();
            }
        }
        let graph = linear(&self.graph, &x.view([b, n])).relu();
        let v = self.scene.forward(features);
        let t = linear(&self.target, targets).relu();
        let joint = linear(&self.merge, &Tensor::cat(&[v, t, graph], 1)).relu();
        self.head.forward(&joint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adjacency_is_symmetric_normalised_with_self_loops() {
        let vectors = vec![0f32; NUM_OBJECTS * 300];
        let g = SceneGraph::from_relations(&[(1, 2), (2, 1), (1, 3)], &vectors).unwrap();
        let at = |i: usize, j: usize| g.adjacency[i * NUM_OBJECTS + j];
        // Node 1 has degree 3 (itself, 2, 3), node 2 degree 2, node 0 only its loop.
        assert!((at(1, 2) - 1.0 / 6f32.sqrt()).abs() < 1e-7);
        assert_eq!(at(1, 2), at(2, 1));
        assert_eq!(at(0, 0), 1.0);
        assert!((at(1, 1) - 1.0 / 3.0).abs() < 1e-7);
        assert_eq!(at(0, 1), 0.0);
    }

    #[test]
    fn bad_relations_and_vectors_are_errors() {
        let vectors = vec![0f32; NUM_OBJECTS * 300];
        assert!(SceneGraph::from_relations(&[(1, 147)], &vectors).is_err());
        assert!(SceneGraph::from_relations(&[], &vectors[..10]).is_err());
    }
}
