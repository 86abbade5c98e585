//! Coloured point clouds from a depth map and its image.

use crate::geometry::Intrinsics;
use crate::io::{DepthMap, RgbImage, is_valid_depth};

/// The horizontal field of view assumed for images without intrinsics, degrees: a
/// typical phone or webcam (60 degrees: fx = W / (2 tan 30 deg) = 0.87 W).
pub const ASSUMED_HFOV_DEG: f64 = 60.0;

/// A coloured point cloud in the camera frame (x right, y down, z forward, metres).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// The points.
    pub points: Vec<[f32; 3]>,
    /// Their colours, 8-bit RGB.
    pub colours: Vec<[u8; 3]>,
}

/// Back-projects every pixel with a depth in (0, `max_depth_m`] through `k`
/// ([`Intrinsics::backproject_pixel`]), coloured by `image` (same size as `depth`).
pub fn point_cloud(depth: &DepthMap, image: &RgbImage, k: &Intrinsics, max_depth_m: f32) -> PointCloud {
    let (w, h) = (depth.width, depth.height);
    assert_eq!((image.width, image.height), (w, h), "the image and its depth map differ in size");
    let n = w * h;
    let mut cloud = PointCloud { points: Vec::with_capacity(n), colours: Vec::with_capacity(n) };
    for v in 0..h {
        for u in 0..w {
            let d = depth.data_m[v * w + u];
            if !(is_valid_depth(d) && d <= max_depth_m) {
                continue;
            }
            let p = k.backproject_pixel(u as f64, v as f64, d as f64);
            cloud.points.push([p[0] as f32, p[1] as f32, p[2] as f32]);
            let c = |ch: usize| (image.data[ch * n + v * w + u] * 255.0).round().clamp(0.0, 255.0) as u8;
            cloud.colours.push([c(0), c(1), c(2)]);
        }
    }
    cloud
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_project_back_to_their_pixels_with_their_colours() {
        let (w, h) = (4, 3);
        let k = Intrinsics::new(5.0, 6.0, 1.5, 1.0);
        let mut data_m: Vec<f32> = (0..w * h).map(|i| 1.0 + i as f32 * 0.5).collect();
        data_m[2] = 0.0; // a hole
        data_m[5] = f32::NAN;
        data_m[11] = 50.0; // beyond the cap
        let depth = DepthMap { width: w, height: h, data_m: data_m.clone() };
        let image = RgbImage { width: w, height: h, data: (0..3 * w * h).map(|i| i as f32 / 255.0).collect() };
        let cloud = point_cloud(&depth, &image, &k, 10.0);
        assert_eq!(cloud.points.len(), w * h - 3);
        let kept: Vec<usize> = (0..w * h).filter(|i| ![2, 5, 11].contains(i)).collect();
        for (p, (&i, c)) in cloud.points.iter().zip(kept.iter().zip(&cloud.colours)) {
            let (u, v) = k.project_point([p[0] as f64, p[1] as f64, p[2] as f64]);
            assert!((u - (i % w) as f64).abs() < 1e-5 && (v - (i / w) as f64).abs() < 1e-5, "pixel {i}: ({u}, {v})");
            assert_eq!(p[2], data_m[i]);
            assert_eq!(*c, [i as u8, (w * h + i) as u8, (2 * w * h + i) as u8]);
        }
    }
}
