//! The object-relation graph of the Scene Prior baseline (Yang et al. 2018), derived from the
//! training rooms instead of Visual Genome.
//!
//! Two kinds of undirected edges between object classes:
//! - **support**: A rests on B in some training room (A's bottom within 5 cm of B's top, and the
//!   centre of A's footprint over B's), e.g. Toaster-CounterTop, Pillow-Sofa, Book-Shelf;
//! - **co-occurrence**: A and B are in the same room in at least half of the training rooms that
//!   have either of them (Jaccard index >= 0.5 over rooms), e.g. Toilet-ToiletPaperHanger.
//!
//! The graph depends only on the generator and the seed, so the actor and the learner build the same
//! one; it also travels inside the sp model's weights (`gcn.adjacency`).

use crate::scene::{generate, GenError, Scene, SCENE_NUMBERS};
use omt_common::model::sp::SceneGraph;
use omt_common::model::{Model, ModelConfig, ModelError, ModelKind};
use omt_common::objects::{split_of, ObjectId, Split, NUM_OBJECTS};
use omt_common::wordvec::WordVectors;
use std::collections::BTreeSet;

/// Vertical tolerance of "rests on", metres.
const SUPPORT_GAP: f32 = 0.05;

/// Fewest rooms-with-both / rooms-with-either for a co-occurrence edge.
const CO_OCCURRENCE: f32 = 0.5;

/// The support pairs of one room: (the object on top, the object under it), each pair once.
pub fn support_pairs(scene: &Scene) -> BTreeSet<(ObjectId, ObjectId)> {
    let mut out = BTreeSet::new();
    let bounds: Vec<_> = scene.instances.iter().map(|i| i.bounds()).collect();
    for (a, ba) in scene.instances.iter().zip(&bounds) {
        let (cx, cz) = ((ba.min[0] + ba.max[0]) / 2.0, (ba.min[2] + ba.max[2]) / 2.0);
        for (b, bb) in scene.instances.iter().zip(&bounds) {
            if a.class == b.class {
                continue;
            }
            let on_top = (ba.min[1] - bb.max[1]).abs() <= SUPPORT_GAP;
            let over = cx >= bb.min[0] && cx <= bb.max[0] && cz >= bb.min[2] && cz <= bb.max[2];
            if on_top && over && ba.min[1] > 0.01 {
                out.insert((a.class, b.class));
            }
        }
    }
    out
}

/// Undirected relations over `scenes`: support pairs and frequent co-occurrences.
pub fn relations(scenes: &[Scene]) -> Vec<(ObjectId, ObjectId)> {
    let mut edges: BTreeSet<(ObjectId, ObjectId)> = BTreeSet::new();
    let mut presence = vec![vec![false; scenes.len()]; NUM_OBJECTS];
    for (r, scene) in scenes.iter().enumerate() {
        for (a, b) in support_pairs(scene) {
            edges.insert((a.min(b), a.max(b)));
        }
        for c in scene.classes() {
            presence[c as usize][r] = true;
        }
    }
    for a in 0..NUM_OBJECTS {
        for b in a + 1..NUM_OBJECTS {
            let (mut both, mut either) = (0usize, 0usize);
            for (&pa, &pb) in presence[a].iter().zip(&presence[b]) {
                both += usize::from(pa && pb);
                either += usize::from(pa || pb);
            }
            if either > 0 && both as f32 >= CO_OCCURRENCE * either as f32 {
                edges.insert((a as ObjectId, b as ObjectId));
            }
        }
    }
    edges.into_iter().collect()
}

/// The relations of the 80 training rooms (1-20 of each type) generated with `seed`.
pub fn training_relations(seed: u64) -> Result<Vec<(ObjectId, ObjectId)>, GenError> {
    let scenes = SCENE_NUMBERS
        .iter()
        .filter(|&&n| split_of(n) == Some(Split::Train))
        .map(|n| generate(&format!("FloorPlan{n}"), seed))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(relations(&scenes))
}

/// Errors building a model with its graph.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    /// The training rooms could not be generated.
    #[error(transparent)]
    Scene(#[from] GenError),
    /// The model could not be built.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Builds the network `cfg` names; for sp, with the graph of the training rooms of `scene_seed`
/// (the seed the dataset was generated with), so that the actor and the learner agree.
pub fn build_model(
    cfg: &ModelConfig,
    feature_dim: i64,
    device: tch::Device,
    scene_seed: u64,
) -> Result<Model, GraphError> {
    if cfg.kind != ModelKind::Sp {
        return Ok(Model::new(cfg, feature_dim, device)?);
    }
    let graph =
        SceneGraph::from_relations(&training_relations(scene_seed)?, WordVectors::global().as_flat())?;
    Ok(Model::with_graph(cfg, feature_dim, device, &graph)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use omt_common::objects::object_id;

    #[test]
    fn training_rooms_give_the_expected_relations() {
        let edges = training_relations(0).unwrap();
        let has = |a: &str, b: &str| {
            let (a, b) = (object_id(a).unwrap(), object_id(b).unwrap());
            edges.contains(&(a.min(b), a.max(b)))
        };
        assert!(has("Toaster", "CounterTop"), "a toaster stands on a counter top");
        assert!(has("Pillow", "Sofa") || has("Pillow", "ArmChair") || has("Pillow", "Bed"));
        assert!(has("Toilet", "ToiletPaperHanger"), "they share every bathroom");
        assert!(!has("Toilet", "Fridge"), "kitchen and bathroom things never meet");
        eprintln!("{} relations over the training rooms", edges.len());
        // Sparse enough for a prior: far fewer than all 147 * 146 / 2 pairs.
        assert!(edges.len() > 50 && edges.len() < 3000, "{} edges", edges.len());
    }
}
