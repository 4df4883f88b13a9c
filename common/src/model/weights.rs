//! Weights on the wire and in checkpoints: every named variable of a VarStore as safetensors bytes,
//! and back with name, shape and dtype validation before anything is overwritten.
//!
//! The names are PyTorch `state_dict` keys, so a checkpoint loads into the PyTorch reference with
//! `load_state_dict(safetensors.torch.load_file(path))`; renaming a variable is a format change
//! (the round-trip tests in `model` guard the names).

use std::collections::{HashMap, HashSet};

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

/// Copies the tensors of safetensors `bytes` into the variables of `vs` ([`copy_named`]). Every
/// variable must be present with its shape and dtype f32, and no tensor may be left over; nothing is
/// written unless all of them match.
pub fn import_safetensors(vs: &VarStore, bytes: &[u8]) -> Result<(), ModelError> {
    let file = SafeTensors::deserialize(bytes)
        .map_err(|e| ModelError::CorruptWeights { reason: format!("{e:?}") })?;
    let mut names = file.names();
    names.sort();
    let mut loaded = Vec::with_capacity(names.len());
    for name in names {
        let view = file.tensor(name).map_err(|e| ModelError::CorruptWeights { reason: format!("{e:?}") })?;
        if view.dtype() != Dtype::F32 {
            return Err(ModelError::TensorDtype { name: name.clone(), found: format!("{:?}", view.dtype()) });
        }
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let data: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        loaded.push((name.clone(), Tensor::from_slice(&data).view(shape.as_slice())));
    }
    copy_named(vs, &loaded).map_err(|e| match e {
        FitError::Missing(name) => ModelError::MissingTensor { name },
        FitError::Unknown(name) | FitError::Duplicate(name) => ModelError::UnexpectedTensor { name },
        FitError::Shape { name, expected, found } => ModelError::TensorShape { name, expected, found },
        FitError::NonFinite(name) => ModelError::NonFiniteTensor { name },
        FitError::Tensor { source, .. } => ModelError::Torch(source),
    })
}

/// Why named tensors do not fit the variables of a model ([`copy_named`]).
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// A tensor's name is no variable of the model.
    #[error("the model has no variable {0:?}")]
    Unknown(String),
    /// A name is given twice.
    #[error("{0:?} is given twice")]
    Duplicate(String),
    /// A variable of the model is not given.
    #[error("the model's variable {0:?} is not given")]
    Missing(String),
    /// A tensor's shape differs from its variable's.
    #[error("{name:?} is {expected:?} in the model, {found:?} given")]
    Shape {
        /// Variable name.
        name: String,
        /// The model's shape.
        expected: Vec<i64>,
        /// The given tensor's shape.
        found: Vec<i64>,
    },
    /// A tensor holds a NaN or an infinity.
    #[error("{0:?} holds a NaN or infinite value")]
    NonFinite(String),
    /// The copy itself failed.
    #[error("copying {name:?}: {source}")]
    Tensor {
        /// Variable name.
        name: String,
        /// libtorch's error.
        source: tch::TchError,
    },
}

/// Copies each `(name, tensor)` into the variable of that name in `vs`: the one function through which
/// weights messages, checkpoints and safetensors files reach a model. Every variable must be given
/// exactly once, with its shape and finite values, and no other name; all of it is checked before the
/// first copy, so tensors that do not fit (another network, a forged message) leave the model as it
/// was. Tensors may be on any device and of any float kind; they are copied to the variable's.
pub fn copy_named(vs: &VarStore, tensors: &[(String, Tensor)]) -> Result<(), FitError> {
    let vars = vs.variables();
    let mut seen = HashSet::with_capacity(tensors.len());
    let mut pairs = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let Some(var) = vars.get(name) else { return Err(FitError::Unknown(name.clone())) };
        if !seen.insert(name.as_str()) {
            return Err(FitError::Duplicate(name.clone()));
        }
        if var.size() != t.size() {
            return Err(FitError::Shape { name: name.clone(), expected: var.size(), found: t.size() });
        }
        let finite = all_finite(t).map_err(|source| FitError::Tensor { name: name.clone(), source })?;
        if !finite {
            return Err(FitError::NonFinite(name.clone()));
        }
        pairs.push((name, var.shallow_clone(), t));
    }
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    if let Some(missing) = names.into_iter().find(|n| !seen.contains(n.as_str())) {
        return Err(FitError::Missing(missing.clone()));
    }
    tch::no_grad(|| {
        for (name, mut var, t) in pairs {
            var.f_copy_(t).map_err(|source| FitError::Tensor { name: name.clone(), source })?;
        }
        Ok(())
    })
}

/// Whether every value of `t` is finite. A contiguous f32 CPU tensor (every weight an actor loads) is
/// read in one pass where it lies; libtorch's `isfinite().all()` takes five passes over it (`==`, `abs`,
/// `!=`, `&`, the reduction) and allocates three temporaries of its size, a sixth of an actor's CPU at
/// five weight versions a second.
fn all_finite(t: &Tensor) -> Result<bool, tch::TchError> {
    if t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous() {
        let n = t.numel();
        if n == 0 {
            return Ok(true);
        }
        // SAFETY: `t` is a contiguous f32 tensor in CPU memory holding `n` values, borrowed for the
        // duration of this read, which nothing writes concurrently (the caller holds it).
        let values = unsafe { std::slice::from_raw_parts(t.data_ptr() as *const f32, n) };
        // A fold, not `all`: no early exit, so the loop vectorises.
        return Ok(values.iter().fold(true, |ok, x| ok & x.is_finite()));
    }
    t.f_isfinite().and_then(|f| f.f_all()).and_then(|a| bool::try_from(&a))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store() -> VarStore {
        let vs = VarStore::new(Device::Cpu);
        let root = vs.root();
        let _ = root.zeros("a", &[2, 3]);
        let _ = root.zeros("b", &[4]);
        vs
    }

    fn given(a: Tensor, b: Tensor) -> Vec<(String, Tensor)> {
        vec![("a".to_owned(), a), ("b".to_owned(), b)]
    }

    #[test]
    fn all_finite_reads_contiguous_tensors_in_place_and_others_through_libtorch() {
        let with = |i: i64, x: f64| {
            let t = Tensor::ones([3, 5], (Kind::Float, Device::Cpu));
            let _ = t.view([-1]).get(i).fill_(x);
            t
        };
        for (i, x, finite) in
            [(0, 1.0, true), (14, f64::NAN, false), (7, f64::INFINITY, false), (3, f64::NEG_INFINITY, false)]
        {
            let t = with(i, x);
            assert_eq!(all_finite(&t).unwrap(), finite, "contiguous, value {x} at {i}");
            // The transpose is not contiguous: libtorch's path, the same answer.
            let tr = t.tr();
            assert!(!tr.is_contiguous());
            assert_eq!(all_finite(&tr).unwrap(), finite, "transposed, value {x} at {i}");
            assert_eq!(all_finite(&t.to_kind(Kind::Double)).unwrap(), finite, "f64, value {x} at {i}");
        }
        assert!(all_finite(&Tensor::zeros([0], (Kind::Float, Device::Cpu))).unwrap());
    }

    #[test]
    fn copy_named_checks_everything_before_the_first_copy() {
        let vs = store();
        let ones = || Tensor::ones([2, 3], (Kind::Float, Device::Cpu));
        let b = || Tensor::ones([4], (Kind::Float, Device::Cpu));
        let nan_b = Tensor::from_slice(&[1.0f32, f32::NAN, 1.0, 1.0]);
        let cases: Vec<(Vec<(String, Tensor)>, &str)> = vec![
            (given(ones(), nan_b), "NaN"),
            (given(ones(), Tensor::ones([5], (Kind::Float, Device::Cpu))), "[4] in the model, [5] given"),
            (vec![("a".to_owned(), ones())], "\"b\" is not given"),
            (vec![("a".to_owned(), ones()), ("a".to_owned(), ones())], "given twice"),
            (
                vec![("a".to_owned(), ones()), ("b".to_owned(), b()), ("c".to_owned(), b())],
                "no variable \"c\"",
            ),
        ];
        for (tensors, says) in cases {
            let e = copy_named(&vs, &tensors).unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
            let a = &vs.variables()["a"];
            assert_eq!(a.abs().sum(Kind::Float).double_value(&[]), 0.0, "nothing written: {e}");
        }
        copy_named(&vs, &given(ones() * 2, b())).unwrap();
        assert_eq!(vs.variables()["a"].sum(Kind::Float).double_value(&[]), 12.0);
    }
}
