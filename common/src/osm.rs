//! The Object-Scene Memory (paper Sec. III-B): for each environment of an actor, a ring buffer of the
//! last T raw scene features and object-context grids, newest at slot 0, with the padding mask that
//! hides the slots the current episode has not filled yet.
//!
//! The memory keeps raw observations, not embeddings, because the reference re-embeds every slot with
//! the current weights at each step; the models keep a cache of those embeddings beside it (aligned
//! with the physical rows here) and recompute it only when the weights change. All environments of
//! one actor advance together (one `push` per step for all of them), so they share one write head and
//! differ only in how many slots are filled.

use tch::{Device, Kind, Tensor};

use crate::dims::shape::GRID_SIDE;

/// Errors of the memory: each names the input at fault and how to fix it.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OsmError {
    /// A memory needs at least one environment and one slot.
    #[error("object-scene memory: {what} is 0; it must be at least 1")]
    Empty {
        /// "envs" or "capacity".
        what: &'static str,
    },
    /// A pushed tensor had the wrong shape.
    #[error("object-scene memory: {input} has shape {found:?}, expected {expected:?}; pass one row per environment")]
    Shape {
        /// Which input.
        input: &'static str,
        /// What the memory expected.
        expected: Vec<i64>,
        /// What it got.
        found: Vec<i64>,
    },
    /// `episode_start` had one flag per environment missing or extra.
    #[error("object-scene memory: episode_start has {found} flags for {envs} environments; give one per environment")]
    Flags {
        /// Number of environments.
        envs: usize,
        /// Number of flags given.
        found: usize,
    },
    /// An environment index out of range.
    #[error("object-scene memory: environment {env} does not exist (the memory has {envs}); use 0..{envs}")]
    Env {
        /// Index asked for.
        env: usize,
        /// Number of environments.
        envs: usize,
    },
}

/// Ring buffers of the last `capacity` raw observations of `envs` environments.
#[derive(Debug)]
pub struct ObjectSceneMemory {
    capacity: usize,
    envs: usize,
    feature_dim: i64,
    /// Physical row of slot 0 (the newest step); `capacity - 1` before the first push.
    head: usize,
    /// Filled slots per environment (at most `capacity`).
    len: Vec<usize>,
    /// Raw scene features `[envs, capacity, F]`, physical order.
    features: Tensor,
    /// Raw grids `[envs, capacity, 16, 16]`, physical order.
    grids: Tensor,
}

impl ObjectSceneMemory {
    /// An empty memory of `capacity` slots for each of `envs` environments, for scene features of
    /// `feature_dim` values.
    pub fn new(envs: usize, capacity: usize, feature_dim: i64, device: Device) -> Result<Self, OsmError> {
        if envs == 0 {
            return Err(OsmError::Empty { what: "envs" });
        }
        if capacity == 0 {
            return Err(OsmError::Empty { what: "capacity" });
        }
        let (k, t) = (envs as i64, capacity as i64);
        Ok(ObjectSceneMemory {
            capacity,
            envs,
            feature_dim,
            head: capacity - 1,
            len: vec![0; envs],
            features: Tensor::zeros([k, t, feature_dim], (Kind::Float, device)),
            grids: Tensor::zeros([k, t, GRID_SIDE, GRID_SIDE], (Kind::Float, device)),
        })
    }

    /// Number of slots per environment (T).
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Number of environments.
    pub fn envs(&self) -> usize {
        self.envs
    }

    /// Filled slots of environment `env`.
    pub fn len(&self, env: usize) -> Result<usize, OsmError> {
        self.len.get(env).copied().ok_or(OsmError::Env { env, envs: self.envs })
    }

    /// Filled slots of the fullest environment: the models read only slots `0..max_len()` (the
    /// slots after it are empty in every environment).
    pub fn max_len(&self) -> usize {
        self.len.iter().copied().max().unwrap_or(0)
    }

    /// Physical row that holds slot `slot` (0 = newest).
    pub fn physical(&self, slot: usize) -> usize {
        (self.head + self.capacity - slot % self.capacity) % self.capacity
    }

    /// Physical rows of slots `0..capacity`, newest first: index a physical-order tensor with it to
    /// get slot order.
    pub fn slot_order(&self) -> Tensor {
        let rows: Vec<i64> = (0..self.capacity).map(|s| self.physical(s) as i64).collect();
        Tensor::from_slice(&rows).to_device(self.features.device())
    }

    /// Empties environment `env` (its episode ended).
    pub fn reset(&mut self, env: usize) -> Result<(), OsmError> {
        let envs = self.envs;
        *self.len.get_mut(env).ok_or(OsmError::Env { env, envs })? = 0;
        Ok(())
    }

    /// Stores one step for every environment: `features [envs, F]`, `grids [envs, 16, 16]`.
    /// Environments whose `episode_start` flag is set are emptied first, so the new step is their
    /// only slot. Returns the physical row written.
    pub fn push(
        &mut self,
        features: &Tensor,
        grids: &Tensor,
        episode_start: &[bool],
    ) -> Result<usize, OsmError> {
        let k = self.envs as i64;
        check_shape("features", features, &[k, self.feature_dim])?;
        check_shape("grids", grids, &[k, GRID_SIDE, GRID_SIDE])?;
        if episode_start.len() != self.envs {
            return Err(OsmError::Flags { envs: self.envs, found: episode_start.len() });
        }
        self.head = (self.head + 1) % self.capacity;
        let row = self.head as i64;
        tch::no_grad(|| {
            self.features.narrow(1, row, 1).copy_(&features.unsqueeze(1));
            self.grids.narrow(1, row, 1).copy_(&grids.unsqueeze(1));
        });
        for (len, &start) in self.len.iter_mut().zip(episode_start) {
            *len = if start { 1 } else { (*len + 1).min(self.capacity) };
        }
        Ok(self.head)
    }

    /// Padding mask `[envs, capacity]` in slot order: `true` where the slot is empty (the key-padding
    /// convention of `torch.nn.MultiheadAttention`).
    pub fn padding_mask(&self) -> Tensor {
        let t = self.capacity;
        let flags: Vec<bool> = self.len.iter().flat_map(|&n| (0..t).map(move |s| s >= n)).collect();
        Tensor::from_slice(&flags).view([self.envs as i64, t as i64]).to_device(self.features.device())
    }

    /// Raw features `[envs, capacity, F]` in physical order (row `physical(s)` is slot `s`).
    pub fn features_physical(&self) -> &Tensor {
        &self.features
    }

    /// Raw grids `[envs, capacity, 16, 16]` in physical order.
    pub fn grids_physical(&self) -> &Tensor {
        &self.grids
    }

    /// Raw features `[envs, capacity, F]` in slot order, newest first.
    pub fn features_window(&self) -> Tensor {
        self.features.index_select(1, &self.slot_order())
    }

    /// Raw grids `[envs, capacity, 16, 16]` in slot order, newest first.
    pub fn grids_window(&self) -> Tensor {
        self.grids.index_select(1, &self.slot_order())
    }
}

fn check_shape(input: &'static str, t: &Tensor, expected: &[i64]) -> Result<(), OsmError> {
    let found = t.size();
    if found != expected {
        return Err(OsmError::Shape { input, expected: expected.to_vec(), found });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(mem: &mut ObjectSceneMemory, values: &[f32], starts: &[bool]) {
        let k = values.len() as i64;
        let f = Tensor::from_slice(values).view([k, 1]).repeat([1, mem.feature_dim]);
        let g = Tensor::from_slice(values).view([k, 1, 1]).repeat([1, GRID_SIDE, GRID_SIDE]);
        mem.push(&f, &g, starts).unwrap();
    }

    fn window(mem: &ObjectSceneMemory, env: i64) -> Vec<f32> {
        let w = mem.features_window().get(env).select(1, 0);
        Vec::<f32>::try_from(&w).unwrap()
    }

    fn mask(mem: &ObjectSceneMemory, env: i64) -> Vec<bool> {
        Vec::<bool>::try_from(&mem.padding_mask().get(env)).unwrap()
    }

    #[test]
    fn newest_is_slot_zero_and_older_steps_follow() {
        let mut mem = ObjectSceneMemory::new(1, 4, 2, Device::Cpu).unwrap();
        step(&mut mem, &[1.0], &[true]);
        step(&mut mem, &[2.0], &[false]);
        assert_eq!(&window(&mem, 0)[..2], &[2.0, 1.0]);
        assert_eq!(mask(&mem, 0), vec![false, false, true, true]);
        let g = Vec::<f32>::try_from(mem.grids_window().get(0).select(1, 3).select(1, 5)).unwrap();
        assert_eq!(&g[..2], &[2.0, 1.0]);
    }

    #[test]
    fn wraps_around_keeping_the_last_capacity_steps() {
        let mut mem = ObjectSceneMemory::new(1, 3, 1, Device::Cpu).unwrap();
        step(&mut mem, &[1.0], &[true]);
        for v in 2..=7 {
            step(&mut mem, &[v as f32], &[false]);
        }
        assert_eq!(window(&mem, 0), vec![7.0, 6.0, 5.0]);
        assert_eq!(mask(&mem, 0), vec![false; 3]);
        assert_eq!(mem.len(0).unwrap(), 3);
    }

    #[test]
    fn episode_start_and_reset_empty_only_their_environment() {
        let mut mem = ObjectSceneMemory::new(2, 3, 1, Device::Cpu).unwrap();
        step(&mut mem, &[1.0, 10.0], &[true, true]);
        step(&mut mem, &[2.0, 20.0], &[false, false]);
        step(&mut mem, &[3.0, 30.0], &[true, false]);
        assert_eq!(mask(&mem, 0), vec![false, true, true]);
        assert_eq!(mask(&mem, 1), vec![false, false, false]);
        assert_eq!(window(&mem, 1), vec![30.0, 20.0, 10.0]);
        mem.reset(1).unwrap();
        assert_eq!(mask(&mem, 1), vec![true, true, true]);
        assert_eq!(mem.len(0).unwrap(), 1);
        assert_eq!(mem.max_len(), 1);
        step(&mut mem, &[4.0, 40.0], &[false, false]);
        assert_eq!(mem.max_len(), 2);
    }

    #[test]
    fn bad_inputs_are_errors_naming_the_input() {
        let mut mem = ObjectSceneMemory::new(2, 3, 4, Device::Cpu).unwrap();
        let f = Tensor::zeros([2, 5], (Kind::Float, Device::Cpu));
        let g = Tensor::zeros([2, 16, 16], (Kind::Float, Device::Cpu));
        let err = mem.push(&f, &g, &[false, false]).unwrap_err();
        assert!(err.to_string().contains("features"), "{err}");
        let f = Tensor::zeros([2, 4], (Kind::Float, Device::Cpu));
        assert_eq!(mem.push(&f, &g, &[false]).unwrap_err(), OsmError::Flags { envs: 2, found: 1 });
        assert_eq!(mem.reset(2).unwrap_err(), OsmError::Env { env: 2, envs: 2 });
        assert!(ObjectSceneMemory::new(0, 3, 4, Device::Cpu).is_err());
        assert!(ObjectSceneMemory::new(1, 0, 4, Device::Cpu).is_err());
    }
}
