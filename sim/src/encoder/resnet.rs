//! ResNet-50, the paper's encoder: tch's `vision::resnet::resnet50_no_final_layer`, whose variable
//! names are torchvision's (`conv1`, `bn1`, `layer1.0.conv1`, `layer1.0.downsample.0`, ...), loaded
//! from a torchvision state dict saved as safetensors.
//!
//! omt ships no ResNet-50 weights (100 MB, and torchvision is not among its dependencies);
//! `docs/encoder.md` shows how to export them. The reference fed Keras' ResNet-50 the full 400x300
//! frame, so by default images are not resized. Inputs are normalised with torchvision's ImageNet
//! mean and standard deviation, which its weights were trained with.

use tch::nn::{self, ModuleT};
use tch::{Device, Kind, Tensor};

use super::preprocess::Normalise;
use super::{EncoderConfig, EncoderError, EncoderInfo, Precision, WeightsFile};

pub(super) const FIX: &str =
    "export torchvision's ResNet-50 state dict with safetensors as docs/encoder.md describes";

const MODEL: &str = "ResNet-50";
/// torchvision's ImageNet normalisation, `(x / 255 - mean) / std` per channel.
pub(super) const NORMALISE: Normalise =
    Normalise { divisor: 255.0, mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225] };

/// ResNet-50 up to the global average pool; 2048-d features.
pub struct ResNet50 {
    // The network's closures hold shallow copies of these variables; the store keeps their names.
    _vs: nn::VarStore,
    net: Box<dyn ModuleT>,
    input_size: Option<[usize; 2]>,
    kind: Kind,
    device: Device,
    info: EncoderInfo,
}

impl std::fmt::Debug for ResNet50 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ResNet50").field("info", &self.info).field("device", &self.device).finish()
    }
}

impl ResNet50 {
    /// Every tensor the network reads from a weights file, with its shape, in name order (the `fc`
    /// classifier and `num_batches_tracked` counters of a torchvision state dict are not read).
    pub fn weight_shapes() -> Vec<(String, Vec<i64>)> {
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = tch::vision::resnet::resnet50_no_final_layer(&vs.root());
        let mut shapes: Vec<_> = vs.variables().into_iter().map(|(name, t)| (name, t.size())).collect();
        shapes.sort();
        shapes
    }

    pub(super) fn new(
        mut weights: WeightsFile,
        config: &EncoderConfig,
        device: Device,
    ) -> Result<Self, EncoderError> {
        let mut vs = nn::VarStore::new(device);
        let net = Box::new(tch::vision::resnet::resnet50_no_final_layer(&vs.root()));
        let mut variables: Vec<_> = vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, mut var) in variables {
            let value = weights.take(&name, &var.size(), MODEL, device)?;
            tch::no_grad(|| var.f_copy_(&value))?;
        }
        vs.freeze();
        if config.precision == Precision::Bf16 {
            vs.bfloat16();
        }
        let kind = config.precision.kind();
        let info = weights.info(config);
        Ok(Self { _vs: vs, net, input_size: config.input_size, kind, device, info })
    }

    /// See [`super::Encoder::info`].
    pub fn info(&self) -> &EncoderInfo {
        &self.info
    }

    /// See [`super::Encoder::device`].
    pub fn device(&self) -> Device {
        self.device
    }

    /// The size images are resized to (`None`: their own).
    pub(super) fn input_size(&self) -> Option<[usize; 2]> {
        self.input_size
    }

    /// `[B, 3, H, W]` input resized and normalised ([`NORMALISE`], f32, on this network's device)
    /// -> `[B, 2048]`.
    pub(super) fn forward_input(&self, input: &Tensor) -> Result<Tensor, EncoderError> {
        let xs = input.f_to_kind(self.kind)?.f_contiguous()?;
        Ok(self.net.forward_t(&xs, false).f_to_kind(Kind::Float)?)
    }
}
