//! The encoders' input: u8 RGB views resized and normalised in one pass over each view, written as a
//! channels-last `[B, 3, H, W]` f32 tensor.
//!
//! The resize is PyTorch's antialiased bilinear interpolation (`interpolate(..., mode="bilinear",
//! antialias=True)`, what the parity fixture feeds the reference network): separable, the width
//! first, each output the weighted mean of the inputs under a triangle filter stretched by the
//! scale when shrinking. The weights are computed as `UpSampleKernel.cpp` computes them (the same
//! float and double steps), so the result matches libtorch's kernel to a few ulps (the unit tests
//! compare them). Doing it here instead of with libtorch's ops saves five passes over the float
//! image per view (u8 to f32, resize width, resize height, normalise, channels-last copy), which
//! cost about as much as a fifth of the network's forward pass at 192x144.

use tch::{Kind, Tensor};

use super::{EncoderError, RgbImage};

/// The normalisation `((x / divisor) - mean[c]) / std[c]` of each resized value `x` in 0..255, with
/// the same float operations in the same order as the tensor expressions it replaces.
#[derive(Clone, Copy, Debug)]
pub(super) struct Normalise {
    /// Divides the 0..255 value first (1 leaves it as is).
    pub divisor: f32,
    /// Subtracted per channel.
    pub mean: [f32; 3],
    /// Divides per channel.
    pub std: [f32; 3],
}

/// One axis of an antialiased bilinear resize: per output position, the first input it reads and
/// the normalised weights of the inputs it averages (`taps` per output, zero-padded).
#[derive(Debug)]
struct Axis {
    first: Vec<usize>,
    count: Vec<usize>,
    weights: Vec<f32>,
    taps: usize,
}

impl Axis {
    /// PyTorch's `_compute_indices_min_size_weights_aa` with `align_corners=false` and the linear
    /// filter (`interp_size` 2); the mixed float/double arithmetic is kept as C++ evaluates it.
    fn new(input: usize, output: usize) -> Axis {
        let scale = input as f32 / output as f32;
        let support = if scale >= 1.0 { (2.0 * 0.5 * f64::from(scale)) as f32 } else { 1.0 };
        let taps = (support.ceil() as usize) * 2 + 1;
        let invscale = if scale >= 1.0 { (1.0 / f64::from(scale)) as f32 } else { 1.0 };
        let (mut first, mut count, mut weights) =
            (Vec::with_capacity(output), Vec::with_capacity(output), vec![0f32; output * taps]);
        for (i, row) in weights.chunks_mut(taps).enumerate() {
            let center = (f64::from(scale) * (i as f64 + 0.5)) as f32;
            let lo = ((f64::from(center - support) + 0.5) as i64).max(0);
            let hi = ((f64::from(center + support) + 0.5) as i64).min(input as i64);
            let n = (hi - lo).clamp(0, taps as i64) as usize;
            let mut total = 0f32;
            for (j, w) in row[..n].iter_mut().enumerate() {
                let x = (f64::from((j as i64 + lo) as f32 - center) + 0.5) * f64::from(invscale);
                let x = (x as f32).abs();
                *w = if x < 1.0 { 1.0 - x } else { 0.0 };
                total += *w;
            }
            if total != 0.0 {
                row[..n].iter_mut().for_each(|w| *w /= total);
            }
            first.push(lo as usize);
            count.push(n);
        }
        Axis { first, count, weights, taps }
    }

    /// The inputs and weights of output `i`.
    fn taps(&self, i: usize) -> (usize, &[f32]) {
        (self.first[i], &self.weights[i * self.taps..i * self.taps + self.count[i]])
    }
}

/// A resize from one image size to another, reusable for every image of that size.
#[derive(Debug)]
struct Resize {
    width: Axis,
    height: Axis,
}

/// Resizes `image` to `out_w x out_h` into `out` (`out_h * out_w * 3` values, HWC, 0..255 scale):
/// the width first into `scratch`, then the height.
fn resize_into(
    image: &RgbImage<'_>,
    r: &Resize,
    out_w: usize,
    out_h: usize,
    scratch: &mut Vec<f32>,
    out: &mut [f32],
) {
    let (w, h) = (image.width(), image.height());
    let src = image.data();
    scratch.clear();
    scratch.resize(h * out_w * 3, 0.0);
    for (row, dst) in src.chunks_exact(w * 3).zip(scratch.chunks_exact_mut(out_w * 3)) {
        for (x, px) in dst.chunks_exact_mut(3).enumerate() {
            let (x0, ws) = r.width.taps(x);
            let mut acc = [0f32; 3];
            for (j, &wt) in ws.iter().enumerate() {
                let s = &row[(x0 + j) * 3..(x0 + j) * 3 + 3];
                if j == 0 {
                    acc = [f32::from(s[0]) * wt, f32::from(s[1]) * wt, f32::from(s[2]) * wt];
                } else {
                    for (a, &v) in acc.iter_mut().zip(s) {
                        *a += f32::from(v) * wt;
                    }
                }
            }
            px.copy_from_slice(&acc);
        }
    }
    let line = out_w * 3;
    for (y, dst) in out.chunks_exact_mut(line).enumerate().take(out_h) {
        let (y0, ws) = r.height.taps(y);
        for (j, &wt) in ws.iter().enumerate() {
            let s = &scratch[(y0 + j) * line..(y0 + j + 1) * line];
            if j == 0 {
                dst.iter_mut().zip(s).for_each(|(d, &v)| *d = v * wt);
            } else {
                dst.iter_mut().zip(s).for_each(|(d, &v)| *d += v * wt);
            }
        }
    }
}

/// The images as one `[B, 3, H, W]` f32 tensor with channels-last strides on the CPU, resized to
/// `size` (`[width, height]`; `None` or the images' own size: not resized) and normalised; `None`
/// for an empty batch. The images must share one size.
pub(super) fn preprocess(
    images: &[RgbImage<'_>],
    size: Option<[usize; 2]>,
    norm: &Normalise,
) -> Result<Option<Tensor>, EncoderError> {
    let Some(first) = images.first() else { return Ok(None) };
    let (w, h) = (first.width(), first.height());
    for (index, im) in images.iter().enumerate() {
        if (im.width(), im.height()) != (w, h) {
            return Err(EncoderError::MixedSizes {
                index,
                width: im.width(),
                height: im.height(),
                width0: w,
                height0: h,
            });
        }
    }
    let [ow, oh] = size.unwrap_or([w, h]);
    let per = ow * oh * 3;
    let mut values = vec![0f32; per * images.len()];
    let resize = ((ow, oh) != (w, h)).then(|| Resize { width: Axis::new(w, ow), height: Axis::new(h, oh) });
    let mut scratch = Vec::new();
    for (im, out) in images.iter().zip(values.chunks_exact_mut(per)) {
        match &resize {
            Some(r) => resize_into(im, r, ow, oh, &mut scratch, out),
            None => out.iter_mut().zip(im.data()).for_each(|(o, &v)| *o = f32::from(v)),
        }
        for px in out.chunks_exact_mut(3) {
            for ((v, mean), std) in px.iter_mut().zip(&norm.mean).zip(&norm.std) {
                *v = (*v / norm.divisor - mean) / std;
            }
        }
    }
    let shape = [images.len() as i64, oh as i64, ow as i64, 3];
    Ok(Some(Tensor::f_from_slice(&values)?.f_view(shape)?.f_permute([0, 3, 1, 2])?.f_to_kind(Kind::Float)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    const PLAIN: Normalise = Normalise { divisor: 1.0, mean: [0.0; 3], std: [1.0; 3] };

    /// Pseudo-random bytes with some structure (edges and gradients), seeded.
    fn image_bytes(w: usize, h: usize, seed: u64) -> Vec<u8> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..w * h * 3)
            .map(|k| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let (x, y) = ((k / 3) % w, (k / 3) / w);
                if (x / 7 + y / 5) % 3 == 0 {
                    (s >> 56) as u8
                } else {
                    ((x * 255) / w) as u8
                }
            })
            .collect()
    }

    /// libtorch's own antialiased resize of the same images, the reference.
    fn libtorch_resize(bytes: &[Vec<u8>], w: usize, h: usize, size: [usize; 2]) -> Tensor {
        let flat: Vec<u8> = bytes.concat();
        Tensor::from_slice(&flat)
            .view([bytes.len() as i64, h as i64, w as i64, 3])
            .permute([0, 3, 1, 2])
            .to_kind(Kind::Float)
            .internal_upsample_bilinear2d_aa([size[1] as i64, size[0] as i64], false, None, None)
    }

    #[test]
    fn the_resize_matches_libtorchs_antialiased_kernel() {
        // Shrinking by non-integer factors (the default 400x300 -> 192x144), an integer one, a mild
        // one, and enlarging (plain bilinear).
        for &(w, h, size) in
            &[(400, 300, [192, 144]), (64, 48, [32, 24]), (50, 41, [37, 29]), (20, 15, [45, 33])]
        {
            let bytes: Vec<Vec<u8>> = (0..2).map(|s| image_bytes(w, h, s + w as u64)).collect();
            let images: Vec<_> = bytes.iter().map(|b| RgbImage::new(w, h, b).unwrap()).collect();
            let ours = preprocess(&images, Some(size), &PLAIN).unwrap().unwrap();
            let theirs = libtorch_resize(&bytes, w, h, size);
            assert_eq!(ours.size(), theirs.size());
            let diff = f64::try_from((&ours - &theirs).abs().max()).unwrap();
            // Values are 0..255; f32 rounding in a different summation order stays within a few ulps.
            assert!(diff < 255.0 * 4.0 * f64::from(f32::EPSILON), "{w}x{h} -> {size:?}: max diff {diff}");
        }
    }

    #[test]
    fn a_constant_image_stays_constant_and_the_output_is_channels_last() {
        let bytes = vec![200u8; 40 * 30 * 3];
        let im = RgbImage::new(40, 30, &bytes).unwrap();
        let t = preprocess(&[im], Some([20, 15]), &PLAIN).unwrap().unwrap();
        assert_eq!(t.size(), [1, 3, 15, 20]);
        assert_eq!(t.stride(), [15 * 20 * 3, 1, 20 * 3, 3]);
        let (lo, hi) = (f64::try_from(t.min()).unwrap(), f64::try_from(t.max()).unwrap());
        assert!((lo - 200.0).abs() < 1e-4 && (hi - 200.0).abs() < 1e-4, "{lo} {hi}");
    }

    #[test]
    fn without_a_resize_values_are_normalised_per_channel_in_pixel_order() {
        let bytes: Vec<u8> = (0..2 * 2 * 3).map(|v| v as u8 * 10).collect();
        let im = RgbImage::new(2, 2, &bytes).unwrap();
        let norm = Normalise { divisor: 2.0, mean: [1.0, 2.0, 3.0], std: [1.0, 2.0, 4.0] };
        let t = preprocess(&[im], None, &norm).unwrap().unwrap().to_device(Device::Cpu);
        // Pixel (x 1, y 0) is bytes 3..6 = 30, 40, 50.
        let px: Vec<f32> = (0..3).map(|c| t.double_value(&[0, c, 0, 1]) as f32).collect();
        assert_eq!(px, [(15.0 - 1.0) / 1.0, (20.0 - 2.0) / 2.0, (25.0 - 3.0) / 4.0]);
        assert_eq!(preprocess(&[im], Some([2, 2]), &norm).unwrap().unwrap().size(), [1, 3, 2, 2]);
    }

    #[test]
    fn mixed_sizes_are_refused_and_an_empty_batch_is_none() {
        let (a, b) = (vec![0u8; 2 * 2 * 3], vec![0u8; 3 * 2 * 3]);
        let ia = RgbImage::new(2, 2, &a).unwrap();
        let ib = RgbImage::new(3, 2, &b).unwrap();
        let err = preprocess(&[ia, ib], None, &PLAIN).unwrap_err().to_string();
        assert!(err.contains("image 1") && err.contains("3x2") && err.contains("2x2"), "{err}");
        assert!(preprocess(&[], None, &PLAIN).unwrap().is_none());
    }
}
