//! The model inputs of K environments for one step, as the actor and evaluation both build them: rows
//! of flat buffers (scene feature, object context grid, target word vector, episode-start flag) that
//! become the tensors of [`Observations`].
//!
//! The buffers are kept between steps, so a loop fills them in place (an environment writes its feature
//! straight into its row) and allocates nothing but the tensors.

use tch::{Device, Tensor};

use super::{ModelError, Observations};
use crate::dims::{GRID_CELLS, GRID_SIDE, WORD_DIM};

/// Reusable input buffers of `envs` environments with `feature_dim`-d scene features.
#[derive(Clone, Debug)]
pub struct ObservationBatch {
    feature_dim: usize,
    features: Vec<f32>,
    grids: Vec<f32>,
    targets: Vec<f32>,
    starts: Vec<bool>,
}

/// Environment `i`'s row of an [`ObservationBatch`], to be written in place.
#[derive(Debug)]
pub struct ObservationRow<'a> {
    /// Its scene feature, `feature_dim` values.
    pub feature: &'a mut [f32],
    /// Its object context grid, [`GRID_CELLS`] values, row-major `[y][x]`.
    pub grid: &'a mut [f32],
    /// Its target's word vector, [`WORD_DIM`] values.
    pub target: &'a mut [f32],
    /// Whether its episode begins with this step.
    pub start: &'a mut bool,
}

impl ObservationRow<'_> {
    /// Copies one environment's observation into the row; each slice must have the row's length.
    pub fn fill(self, feature: &[f32], grid: &[f32], target: &[f32], start: bool) -> Result<(), ModelError> {
        for (input, to, from) in [
            ("features", self.feature, feature),
            ("grids", self.grid, grid),
            ("targets", self.target, target),
        ] {
            if to.len() != from.len() {
                return Err(ModelError::Input {
                    input: input.to_owned(),
                    reason: format!("one environment gave {} values, its row holds {}", from.len(), to.len()),
                });
            }
            to.copy_from_slice(from);
        }
        *self.start = start;
        Ok(())
    }

    /// Zeros the row of an environment that has nothing to show (it runs no episode), marked as a
    /// start so that no memory carries over.
    pub fn clear(self) {
        self.feature.fill(0.0);
        self.grid.fill(0.0);
        self.target.fill(0.0);
        *self.start = true;
    }
}

/// The tensors of one [`ObservationBatch`], on the model's device.
#[derive(Debug)]
pub struct ObservationTensors {
    features: Tensor,
    grids: Tensor,
    targets: Tensor,
    starts: Vec<bool>,
}

impl ObservationTensors {
    /// The inputs of [`super::Model::act`].
    pub fn observations(&self) -> Observations<'_> {
        Observations {
            features: &self.features,
            grids: &self.grids,
            targets: &self.targets,
            episode_start: &self.starts,
            dropout_keys: None,
        }
    }
}

impl ObservationBatch {
    /// Zeroed buffers, every environment at an episode start.
    pub fn new(envs: usize, feature_dim: usize) -> ObservationBatch {
        ObservationBatch {
            feature_dim,
            features: vec![0.0; envs * feature_dim],
            grids: vec![0.0; envs * GRID_CELLS],
            targets: vec![0.0; envs * WORD_DIM],
            starts: vec![true; envs],
        }
    }

    /// Environments K.
    pub fn envs(&self) -> usize {
        self.starts.len()
    }

    /// Environment `i`'s row, or `None` beyond the last.
    pub fn row(&mut self, i: usize) -> Option<ObservationRow<'_>> {
        let fd = self.feature_dim;
        let start = self.starts.get_mut(i)?;
        Some(ObservationRow {
            feature: &mut self.features[i * fd..(i + 1) * fd],
            grid: &mut self.grids[i * GRID_CELLS..(i + 1) * GRID_CELLS],
            target: &mut self.targets[i * WORD_DIM..(i + 1) * WORD_DIM],
            start,
        })
    }

    /// The rows as tensors `[K, F]`, `[K, 16, 16]` and `[K, 300]` on `device`.
    pub fn tensors(&self, device: Device) -> ObservationTensors {
        let (k, fd) = (self.envs() as i64, self.feature_dim as i64);
        let (side, word) = (GRID_SIDE as i64, WORD_DIM as i64);
        ObservationTensors {
            features: Tensor::from_slice(&self.features).view([k, fd]).to_device(device),
            grids: Tensor::from_slice(&self.grids).view([k, side, side]).to_device(device),
            targets: Tensor::from_slice(&self.targets).view([k, word]).to_device(device),
            starts: self.starts.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_land_in_their_place_and_cleared_rows_start_episodes() {
        let mut b = ObservationBatch::new(2, 3);
        let grid: Vec<f32> = (0..GRID_CELLS).map(|c| c as f32).collect();
        let target = vec![0.5; WORD_DIM];
        b.row(1).unwrap().fill(&[1.0, 2.0, 3.0], &grid, &target, false).unwrap();
        assert!(b.row(2).is_none());
        let e = b.row(0).unwrap().fill(&[1.0], &grid, &target, false).unwrap_err().to_string();
        assert!(e.contains("features") && e.contains("1 values"), "{e}");
        let t = b.tensors(Device::Cpu);
        let obs = t.observations();
        assert_eq!(obs.features.size(), [2, 3]);
        assert_eq!(obs.features.double_value(&[1, 2]), 3.0);
        assert_eq!(obs.grids.size(), [2, 16, 16]);
        assert_eq!(obs.grids.double_value(&[1, 1, 0]), 16.0, "row-major [y][x]");
        assert_eq!(obs.targets.double_value(&[1, 299]), 0.5);
        assert_eq!(obs.targets.double_value(&[0, 0]), 0.0);
        assert_eq!(obs.episode_start, [true, false]);
        b.row(1).unwrap().clear();
        let t = b.tensors(Device::Cpu);
        assert_eq!(t.observations().episode_start, [true, true]);
        assert_eq!(t.observations().features.abs().sum(tch::Kind::Float).double_value(&[]), 0.0);
    }
}
