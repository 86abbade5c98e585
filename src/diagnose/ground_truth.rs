//! Ground-truth stand-ins for the networks' outputs: the recorded depth as a disparity
//! pyramid (and wrong variants of it); the recorded poses come from
//! [`Batch::src_from_ref_tensors`].

use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Device, Tensor, TensorData};

use crate::data::Batch;

/// A depth map to put in DepthNet's place.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DepthVariant {
    /// The recorded depth (holes filled with the frame's median).
    GroundTruth,
    /// One depth everywhere: each frame's median recorded depth.
    Constant,
    /// The recorded depth times a factor (a wrong scale for the given poses).
    Scaled(f64),
    /// The recorded depth box-blurred over a window of `2r + 1` pixels.
    Blurred(usize),
}

impl DepthVariant {
    /// A short label for tables.
    pub fn label(&self) -> String {
        match self {
            DepthVariant::GroundTruth => "ground truth".into(),
            DepthVariant::Constant => "constant (median)".into(),
            DepthVariant::Scaled(s) => format!("ground truth x{s}"),
            DepthVariant::Blurred(r) => {
                format!("ground truth blurred ({}x{} box)", 2 * r + 1, 2 * r + 1)
            }
        }
    }
}

/// One frame's depth (`h * w`, metres, holes 0 / non-finite) as `variant`, every pixel
/// finite and positive; `None` when the frame has no valid pixel.
pub fn depth_as(frame: &[f32], h: usize, w: usize, variant: DepthVariant) -> Option<Vec<f32>> {
    let mut valid: Vec<f32> = frame.iter().copied().filter(|d| d.is_finite() && *d > 0.0).collect();
    if valid.is_empty() {
        return None;
    }
    let med = crate::eval::upper_median(&mut valid);
    let filled: Vec<f32> = frame.iter().map(|&d| if d.is_finite() && d > 0.0 { d } else { med }).collect();
    Some(match variant {
        DepthVariant::GroundTruth => filled,
        DepthVariant::Constant => vec![med; h * w],
        DepthVariant::Scaled(s) => filled.iter().map(|d| d * s as f32).collect(),
        DepthVariant::Blurred(r) => box_blur(&filled, h, w, r),
    })
}

/// Box mean over a `(2r + 1)^2` window, clamped to the image (border windows average
/// the pixels inside). Separable: rows, then columns.
fn box_blur(v: &[f32], h: usize, w: usize, r: usize) -> Vec<f32> {
    let pass = |src: &[f32], len: usize, lines: usize, at: &dyn Fn(usize, usize) -> usize| {
        let mut out = vec![0.0f32; src.len()];
        for line in 0..lines {
            for i in 0..len {
                let (lo, hi) = (i.saturating_sub(r), (i + r).min(len - 1));
                let sum: f32 = (lo..=hi).map(|j| src[at(line, j)]).sum();
                out[at(line, i)] = sum / (hi - lo + 1) as f32;
            }
        }
        out
    };
    let rows = pass(v, w, h, &|y, x| y * w + x);
    pass(&rows, h, w, &|x, y| y * w + x)
}

/// `seq/id` of a batch's first snippet, to name it in errors.
pub fn first_id(batch: &Batch) -> String {
    batch.ids.first().map(|(s, i)| format!("{s}/{i}")).unwrap_or_default()
}

/// The disparity pyramid (scales 0..`num_scales`, per frame, `[batch, 1, H_k, W_k]`)
/// of `variant` for every frame of `batch`, in the layout of
/// [`crate::train::Prediction::disps`]; coarser scales area-average the full-resolution
/// depth. `None` when a frame has no ground truth.
pub fn disparity_pyramid(batch: &Batch, variant: DepthVariant, num_scales: usize, device: &Device) -> Option<Vec<Vec<Tensor<4>>>> {
    let gt = batch.depth_m.as_ref()?;
    let (b, n, h, w) = (batch.batch_size, batch.snippet_len, batch.height, batch.width);
    let mut per_frame = Vec::with_capacity(n);
    for i in 0..n {
        let mut data = Vec::with_capacity(b * h * w);
        for s in 0..b {
            let frame = &gt[(s * n + i) * h * w..(s * n + i + 1) * h * w];
            data.extend(depth_as(frame, h, w, variant)?);
        }
        per_frame.push(Tensor::<4>::from_data(TensorData::new(data, [b, 1, h, w]), device));
    }
    Some(
        (0..num_scales)
            .map(|k| {
                per_frame
                    .iter()
                    .map(|d| if k == 0 { d.clone() } else { adaptive_avg_pool2d(d.clone(), [h >> k, w >> k]) }.recip())
                    .collect()
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_of_a_frame() {
        // 2x3 frame with one hole; median of the 5 valid values is 3.
        let f = [1.0, 2.0, 0.0, 3.0, 4.0, 5.0];
        assert_eq!(depth_as(&f, 2, 3, DepthVariant::GroundTruth).unwrap(), vec![1.0, 2.0, 3.0, 3.0, 4.0, 5.0]);
        assert_eq!(depth_as(&f, 2, 3, DepthVariant::Constant).unwrap(), vec![3.0; 6]);
        assert_eq!(depth_as(&f, 2, 3, DepthVariant::Scaled(2.0)).unwrap(), vec![2.0, 4.0, 6.0, 6.0, 8.0, 10.0]);
        // A window larger than the frame gives the mean everywhere.
        let b = depth_as(&f, 2, 3, DepthVariant::Blurred(5)).unwrap();
        assert!(b.iter().all(|v| (v - 3.0).abs() < 1e-6), "{b:?}");
        // Radius 1 at the corner (0, 0): mean of rows 0-1, columns 0-1 = (1 + 2 + 3 + 4) / 4.
        let b = depth_as(&f, 2, 3, DepthVariant::Blurred(1)).unwrap();
        assert!((b[0] - 2.5).abs() < 1e-6, "{b:?}");
        assert!(depth_as(&[0.0, f32::NAN], 1, 2, DepthVariant::GroundTruth).is_none());
    }
}
