//! Weak rectification (Bian et al. 2020, "Unsupervised depth learning in challenging
//! indoor video: weak rectification to rescue"): a neighbour frame re-rendered as if its
//! camera had the reference camera's orientation, so that what is left between the two
//! is (mostly) translation, the motion whose parallax carries depth.
//!
//! A pure rotation maps pixels by the homography `K R K^-1` whatever the depth, so
//! rectifying needs only the rotation. It comes from the recording's poses or from
//! [`estimate_rotation`], a direct (photometric) alignment of the two images under a
//! rotation-only motion model. Bian et al. take the rotation from ORB matches and the
//! essential matrix (OpenCV); no Rust crate in this project's reach does feature
//! matching or direct alignment, so the alignment is written here: a coarse-to-fine
//! Gauss-Newton fit of 3 rotation parameters, a few hundred lines of arithmetic. A
//! rotation-only fit also absorbs the part of a sideways translation that looks like a
//! turn at the scene's mean depth; the rectification is "weak" and the networks learn
//! what is left.
//!
//! Images here are host planes, row-major, `width x height`, pixel centres at integer
//! coordinates (module docs of [`crate::geometry`]).

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::Intrinsics;

/// Options of [`estimate_rotation`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotationFit {
    /// Gauss-Newton iterations at most, per pyramid level.
    pub iterations: usize,
    /// Smallest pyramid level's width, pixels (levels halve the size down to it).
    pub min_width: usize,
    /// Huber threshold on the residual of the normalised images (unit variance).
    pub huber: f64,
}

impl Default for RotationFit {
    fn default() -> Self {
        Self { iterations: 20, min_width: 12, huber: 0.5 }
    }
}

/// The rotation `src_from_ref` (maps reference-camera directions to source-camera
/// directions, `d_src = R d_ref`) that best aligns `source` with `reference` when the
/// camera only turns: the source sampled at `K R K^-1 p` matches the reference at `p`.
///
/// `reference` and `source` are grey planes (any units: each is normalised to zero mean
/// and unit variance first, which absorbs an exposure change), both `width x height`,
/// with intrinsics `k`. Coarse to fine over a 2x pyramid; robust (Huber) least squares.
/// Starts from no rotation; meant for neighbouring frames (a few degrees to ~15).
pub fn estimate_rotation(
    reference: &[f32],
    source: &[f32],
    width: usize,
    height: usize,
    k: &Intrinsics,
    fit: &RotationFit,
) -> Matrix3<f64> {
    assert_eq!(reference.len(), width * height, "reference plane size");
    assert_eq!(source.len(), width * height, "source plane size");
    let mut levels = vec![(normalised(reference), normalised(source), width, height, *k)];
    while levels.last().is_some_and(|l| l.2 / 2 >= fit.min_width.max(4) && l.3 / 2 >= 4) {
        let (r, s, w, h, k) = levels.last().expect("non-empty");
        let (r2, w2, h2) = half_size(r, *w, *h);
        let (s2, _, _) = half_size(s, *w, *h);
        levels.push((r2, s2, w2, h2, k.resized(0.5, 0.5)));
    }
    let mut rotation = Rotation3::identity();
    for (reference, source, w, h, k) in levels.iter().rev() {
        let (gx, gy) = gradients(source, *w, *h);
        for _ in 0..fit.iterations {
            let Some(step) = gauss_newton_step(reference, source, &gx, &gy, *w, *h, k, rotation.matrix(), fit.huber) else {
                break;
            };
            rotation = Rotation3::new(step) * rotation;
            if step.norm() < 1e-7 {
                break;
            }
        }
    }
    rotation.into_inner()
}

/// One Gauss-Newton step `delta` (axis-angle, radians) for `R <- exp(delta) R`, or `None`
/// when too few pixels overlap to determine it.
#[allow(clippy::too_many_arguments)]
fn gauss_newton_step(
    reference: &[f32],
    source: &[f32],
    gx: &[f32],
    gy: &[f32],
    w: usize,
    h: usize,
    k: &Intrinsics,
    r: &Matrix3<f64>,
    huber: f64,
) -> Option<Vector3<f64>> {
    let mut hessian = Matrix3::<f64>::zeros();
    let mut gradient = Vector3::<f64>::zeros();
    let mut used = 0usize;
    for v in 0..h {
        for u in 0..w {
            let q = r * Vector3::from(k.backproject_pixel(u as f64, v as f64, 1.0));
            if q.z <= 1e-6 {
                continue;
            }
            let (x, y) = k.project_point(q.into());
            if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
                continue;
            }
            let residual = sample(source, w, h, x, y) - reference[v * w + u] as f64;
            // d pixel / d q (projection), then d q / d delta = -[q]x: the row vector
            // a^T (-[q]x) is (q x a)^T.
            let (ix, iy) = (sample(gx, w, h, x, y), sample(gy, w, h, x, y));
            let a = Vector3::new(ix * k.fx / q.z, iy * k.fy / q.z, -(ix * k.fx * q.x + iy * k.fy * q.y) / (q.z * q.z));
            let jacobian = q.cross(&a);
            let weight = if residual.abs() <= huber { 1.0 } else { huber / residual.abs() };
            hessian += weight * jacobian * jacobian.transpose();
            gradient += weight * residual * jacobian;
            used += 1;
        }
    }
    if used < 16 {
        return None;
    }
    hessian.try_inverse().map(|inv| -(inv * gradient))
}

/// Re-renders `image` (`channels` planes of `width x height`, e.g. planar RGB) as seen
/// by a camera at the same place turned by `src_from_rect` (`d_src = R d_rect`): each
/// output pixel `p` samples the input bilinearly at `K R K^-1 p`, edges repeated where
/// that falls outside. With `R` = the neighbour's `src_from_ref` rotation, the output
/// has the reference camera's orientation.
pub fn rotate_image(image: &[f32], channels: usize, width: usize, height: usize, k: &Intrinsics, src_from_rect: &Matrix3<f64>) -> Vec<f32> {
    let plane = width * height;
    assert_eq!(image.len(), channels * plane, "image size");
    let mut out = vec![0.0f32; image.len()];
    for v in 0..height {
        for u in 0..width {
            let (x, y) = map_pixel(k, src_from_rect, u, v).unwrap_or((u as f64, v as f64));
            let (x, y) = (x.clamp(0.0, (width - 1) as f64), y.clamp(0.0, (height - 1) as f64));
            for c in 0..channels {
                out[c * plane + v * width + u] = sample(&image[c * plane..(c + 1) * plane], width, height, x, y) as f32;
            }
        }
    }
    out
}

/// [`rotate_image`] for a depth map (metres, 0 = none): nearest-pixel sampling (depth is
/// not interpolated across edges), each point's z re-expressed in the turned camera;
/// 0 where the sample falls outside the map or has no depth.
pub fn rotate_depth(depth_m: &[f32], width: usize, height: usize, k: &Intrinsics, src_from_rect: &Matrix3<f64>) -> Vec<f32> {
    assert_eq!(depth_m.len(), width * height, "depth size");
    let rect_from_src = src_from_rect.transpose();
    let mut out = vec![0.0f32; depth_m.len()];
    for v in 0..height {
        for u in 0..width {
            let Some((x, y)) = map_pixel(k, src_from_rect, u, v) else { continue };
            let (i, j) = (y.round(), x.round());
            if !(i >= 0.0 && j >= 0.0 && i <= (height - 1) as f64 && j <= (width - 1) as f64) {
                continue;
            }
            let z = depth_m[i as usize * width + j as usize];
            if !(z.is_finite() && z > 0.0) {
                continue;
            }
            let p = Vector3::from(k.backproject_pixel(j, i, z as f64));
            let z_rect = (rect_from_src * p).z;
            if z_rect > 0.0 {
                out[v * width + u] = z_rect as f32;
            }
        }
    }
    out
}

/// Where the turned camera's pixel (`u`, `v`) lies in the original image, or `None` when
/// its ray points behind the original camera.
fn map_pixel(k: &Intrinsics, src_from_rect: &Matrix3<f64>, u: usize, v: usize) -> Option<(f64, f64)> {
    let q = src_from_rect * Vector3::from(k.backproject_pixel(u as f64, v as f64, 1.0));
    (q.z > 1e-6).then(|| k.project_point(q.into()))
}

/// The grey plane of planar RGB (`3 x width x height`): the channels' mean.
pub fn grey(rgb: &[f32], width: usize, height: usize) -> Vec<f32> {
    let plane = width * height;
    assert_eq!(rgb.len(), 3 * plane, "RGB size");
    (0..plane).map(|i| (rgb[i] + rgb[plane + i] + rgb[2 * plane + i]) / 3.0).collect()
}

/// Bilinear sample at (`x`, `y`) inside `[0, w-1] x [0, h-1]`.
pub(super) fn sample(plane: &[f32], w: usize, h: usize, x: f64, y: f64) -> f64 {
    let (x0, y0) = ((x.floor() as usize).min(w - 1), (y.floor() as usize).min(h - 1));
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let at = |yy: usize, xx: usize| plane[yy * w + xx] as f64;
    let top = at(y0, x0) * (1.0 - fx) + at(y0, x1) * fx;
    let bottom = at(y1, x0) * (1.0 - fx) + at(y1, x1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// Central-difference gradients (one-sided at the borders), per pixel.
pub(super) fn gradients(plane: &[f32], w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
    let mut gx = vec![0.0; plane.len()];
    let mut gy = vec![0.0; plane.len()];
    for v in 0..h {
        for u in 0..w {
            let (l, r) = (u.saturating_sub(1), (u + 1).min(w - 1));
            let (t, b) = (v.saturating_sub(1), (v + 1).min(h - 1));
            gx[v * w + u] = (plane[v * w + r] - plane[v * w + l]) / (r - l).max(1) as f32;
            gy[v * w + u] = (plane[b * w + u] - plane[t * w + u]) / (b - t).max(1) as f32;
        }
    }
    (gx, gy)
}

/// Zero mean, unit variance (a flat plane is only centred).
pub(super) fn normalised(plane: &[f32]) -> Vec<f32> {
    let n = plane.len().max(1) as f64;
    let mean = plane.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = plane.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let scale = if var > 1e-12 { 1.0 / var.sqrt() } else { 1.0 };
    plane.iter().map(|&v| ((v as f64 - mean) * scale) as f32).collect()
}

/// 2x2 box downsampling (an odd last row or column is dropped), so that the new
/// intrinsics are exactly `k.resized(0.5, 0.5)`.
pub(super) fn half_size(plane: &[f32], w: usize, h: usize) -> (Vec<f32>, usize, usize) {
    let (w2, h2) = (w / 2, h / 2);
    let mut out = Vec::with_capacity(w2 * h2);
    for v in 0..h2 {
        for u in 0..w2 {
            let at = |dv: usize, du: usize| plane[(2 * v + dv) * w + 2 * u + du];
            out.push((at(0, 0) + at(0, 1) + at(1, 0) + at(1, 1)) / 4.0);
        }
    }
    (out, w2, h2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::euler_to_rotation;

    /// A smooth, textured grey plane (sums of sines of different orientations).
    fn texture(w: usize, h: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                let (x, y) = (u as f32, v as f32);
                out.push(
                    0.5 + 0.2 * (0.21 * x + 0.13 * y).sin()
                        + 0.15 * (0.07 * x - 0.29 * y).cos()
                        + 0.1 * (0.4 * x * 0.3 + 0.05 * y * y * 0.02).sin(),
                );
            }
        }
        out
    }

    fn angle_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        let d = a * b.transpose();
        (((d.trace() - 1.0) / 2.0).clamp(-1.0, 1.0)).acos().to_degrees()
    }

    #[test]
    fn recovers_a_pure_rotation() {
        let (w, h) = (96, 72);
        let k = Intrinsics::from_hfov(w, h, 60.0);
        // A wider texture so that the rotated view stays inside it: render the source
        // as the reference turned by R, i.e. source(p) = reference(K R^T K^-1 p).
        let reference = texture(w, h);
        for (rx, ry, rz) in [(0.02, -0.035, 0.01), (-0.04, 0.05, -0.02), (0.0, 0.0, 0.0)] {
            let r = euler_to_rotation(rx, ry, rz);
            // rotate_image samples its input at K M K^-1 p: with M = R^T the output is
            // the view of a camera with d_src = R d_ref.
            let source = rotate_image(&reference, 1, w, h, &k, &r.transpose());
            let estimate = estimate_rotation(&reference, &source, w, h, &k, &RotationFit::default());
            let err = angle_deg(&estimate, &r);
            let size = angle_deg(&r, &Matrix3::identity());
            assert!(err < 0.1 + 0.05 * size, "rotation of {size:.2} deg recovered with an error of {err:.3} deg");
        }
    }

    #[test]
    fn rotating_there_and_back_restores_the_interior() {
        let (w, h) = (64, 48);
        let k = Intrinsics::from_hfov(w, h, 60.0);
        let image = texture(w, h);
        let r = euler_to_rotation(0.01, -0.02, 0.005);
        let back = rotate_image(&rotate_image(&image, 1, w, h, &k, &r), 1, w, h, &k, &r.transpose());
        let mut worst = 0.0f32;
        for v in 8..h - 8 {
            for u in 8..w - 8 {
                worst = worst.max((back[v * w + u] - image[v * w + u]).abs());
            }
        }
        // Two bilinear resamplings of a smooth texture.
        assert!(worst < 0.02, "largest difference {worst}");
        // The identity changes nothing.
        assert_eq!(rotate_image(&image, 1, w, h, &k, &Matrix3::identity()), image);
    }

    #[test]
    fn rotated_depth_keeps_the_points() {
        let (w, h) = (32, 24);
        let k = Intrinsics::from_hfov(w, h, 60.0);
        // A fronto-parallel wall at 2 m, seen by a camera turned by 5 degrees about y.
        let depth = vec![2.0f32; w * h];
        let r = euler_to_rotation(0.0, 5f64.to_radians(), 0.0);
        let out = rotate_depth(&depth, w, h, &k, &r);
        // Each valid output pixel's point, moved back into the original camera, lies on
        // the wall (z = 2 up to the nearest-pixel rounding).
        let mut checked = 0;
        for v in 0..h {
            for u in 0..w {
                let z = out[v * w + u];
                if z == 0.0 {
                    continue;
                }
                let p = Vector3::from(k.backproject_pixel(u as f64, v as f64, z as f64));
                let z_src = (r * p).z;
                assert!((z_src - 2.0).abs() < 0.03, "pixel ({u}, {v}): z in the original camera {z_src}");
                checked += 1;
            }
        }
        assert!(checked > w * h / 2, "{checked} valid pixels");
    }
}
