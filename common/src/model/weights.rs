//! Weights on the wire and in checkpoints: every named variable of a VarStore as safetensors bytes,
//! and back with name, shape and dtype validation before anything is overwritten.
//!
//! The names are PyTorch `state_dict` keys, so a checkpoint loads into the PyTorch reference with
//! `load_state_dict(safetensors.torch.load_file(path))`; renaming a variable is a format change
//! (the round-trip tests in `model` guard the names).

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use super::ModelError;

/// The variables of `vs` (sorted by name) and `metadata` as safetensors bytes.
pub fn export_safetensors(vs: &VarStore, metadata: HashMap<String, String>) -> Result<Vec<u8>, ModelError> {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    if vars.is_empty() {
        // safetensors 0.3 writes a malformed header for zero tensors; write the valid one here.
        let header = serde_json::json!({ "__metadata__": metadata }).to_string();
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        return Ok(bytes);
    }
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut buffers = Vec::with_capacity(vars.len());
    for (name, t) in &vars {
        let data: Vec<f32> =
            Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).contiguous().view(-1))
                .map_err(|e| ModelError::Export { reason: format!("tensor {name}: {e}") })?;
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        buffers.push((name.clone(), t.size().iter().map(|&d| d as usize).collect::<Vec<_>>(), bytes));
    }
    let views = buffers
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| ModelError::Export { reason: format!("tensor {name}: {e:?}") })
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::tensor::serialize(views, &Some(metadata))
        .map_err(|e| ModelError::Export { reason: format!("{e:?}") })
}

/// The metadata stored in safetensors `bytes` (empty when there is none).
pub fn read_metadata(bytes: &[u8]) -> Result<HashMap<String, String>, ModelError> {
    let (_, meta) = SafeTensors::read_metadata(bytes)
        .map_err(|e| ModelError::CorruptWeights { reason: format!("{e:?}") })?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// Copies the tensors of safetensors `bytes` into the variables of `vs`. Every variable must be
/// present with its shape and dtype f32, and no tensor may be left over; nothing is written
/// unless all of them match.
pub fn import_safetensors(vs: &VarStore, bytes: &[u8]) -> Result<(), ModelError> {
    let file = SafeTensors::deserialize(bytes)
        .map_err(|e| ModelError::CorruptWeights { reason: format!("{e:?}") })?;
    let vars = vs.variables();
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    let mut loaded = Vec::with_capacity(names.len());
    for name in names {
        let view = file.tensor(name).map_err(|_| ModelError::MissingTensor { name: name.clone() })?;
        let expected: Vec<i64> = vars[name].size();
        let found: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        if found != expected {
            return Err(ModelError::TensorShape { name: name.clone(), expected, found });
        }
        if view.dtype() != Dtype::F32 {
            return Err(ModelError::TensorDtype { name: name.clone(), found: format!("{:?}", view.dtype()) });
        }
        let data: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        loaded.push((name.clone(), Tensor::from_slice(&data).view(found.as_slice())));
    }
    if let Some(extra) = file.names().into_iter().find(|n| !vars.contains_key(n.as_str())) {
        return Err(ModelError::UnexpectedTensor { name: extra.clone() });
    }
    tch::no_grad(|| {
        for (name, t) in &loaded {
            vars[name].shallow_clone().copy_(&t.to_device(vars[name].device()));
        }
    });
    Ok(())
}
