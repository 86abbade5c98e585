//! Depth-to-colour registration: the depth camera's measurements moved into the colour
//! camera geometrically, with a z-buffer and holes kept as holes.

use std::path::Path;

use nalgebra::{Matrix4, Vector4};

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// How depth pixels are back-projected into the depth camera frame.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthRays {
    /// A pinhole model: the ray of pixel (row i, column j) is
    /// `((j - cx) / fx, (i - cy) / fy, 1)`.
    Pinhole(Intrinsics),
    /// A per-pixel table (row-major, one `(x, y)` per pixel): the ray of each pixel at
    /// unit depth is `(x, y, 1)`, x along the image columns and y along the rows (the
    /// camera convention of indoor-geonet); it carries the lens distortion a pinhole
    /// model lacks.
    Table(Vec<[f32; 2]>),
}

impl DepthRays {
    /// Reads a ray table of `width x height` float32 `(x, y)` pairs (little-endian), such
    /// as a Kinect SDK `DepthToCameraTable.raw` (`GetDepthFrameToCameraSpaceTable`). The
    /// SDK's camera space has y pointing up: `flip_y` turns it to rows-down.
    pub fn read_table(path: &Path, width: usize, height: usize, flip_y: bool) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let need = width * height * 8;
        if bytes.len() != need {
            return Err(Error::format(
                path,
                format!("a {width}x{height} ray table needs {need} bytes (two float32 a pixel), the file has {}", bytes.len()),
            ));
        }
        let f = |c: &[u8]| f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        let sign = if flip_y { -1.0 } else { 1.0 };
        let rays: Vec<[f32; 2]> = bytes.chunks_exact(8).map(|c| [f(&c[0..4]), sign * f(&c[4..8])]).collect();
        if let Some(i) = rays.iter().position(|r| !(r[0].is_finite() && r[1].is_finite())) {
            return Err(Error::format(path, format!("the ray of pixel {i} (row {}, column {}) is not finite", i / width, i % width)));
        }
        Ok(DepthRays::Table(rays))
    }

    fn ray(&self, i: usize, j: usize, width: usize) -> (f64, f64) {
        match self {
            DepthRays::Pinhole(k) => ((j as f64 - k.cx) / k.fx, (i as f64 - k.cy) / k.fy),
            DepthRays::Table(t) => {
                let r = t[i * width + j];
                (r[0] as f64, r[1] as f64)
            }
        }
    }
}

/// Registers a depth map into the colour camera: each depth pixel is back-projected
/// along its ray, moved by `colour_from_depth` (metres), projected with `k_colour` onto
/// the nearest colour pixel; where several land on one pixel the nearest wins
/// (z-buffer). Holes (0 or non-finite) stay 0, and colour pixels no depth pixel lands on
/// are 0. The result is the colour camera's z, metres, `colour_size` = (width, height).
///
/// A `DepthRays::Table` must have one ray per depth pixel (checked when it is read).
pub fn register_depth(
    depth_m: &[f32],
    depth_size: (usize, usize),
    rays: &DepthRays,
    colour_from_depth: &Matrix4<f64>,
    k_colour: &Intrinsics,
    colour_size: (usize, usize),
) -> Vec<f32> {
    let (dw, dh) = depth_size;
    let (cw, ch) = colour_size;
    debug_assert_eq!(depth_m.len(), dw * dh, "depth map size");
    let mut out = vec![0f32; cw * ch];
    for i in 0..dh {
        for j in 0..dw {
            let d = depth_m[i * dw + j] as f64;
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let (rx, ry) = rays.ray(i, j, dw);
            let q = colour_from_depth * Vector4::new(rx * d, ry * d, d, 1.0);
            if q.z <= 0.0 {
                continue;
            }
            let (u, v) = ((k_colour.fx * q.x / q.z + k_colour.cx).round(), (k_colour.fy * q.y / q.z + k_colour.cy).round());
            if u < 0.0 || v < 0.0 || u >= cw as f64 || v >= ch as f64 {
                continue;
            }
            let idx = v as usize * cw + u as usize;
            if out[idx] == 0.0 || (q.z as f32) < out[idx] {
                out[idx] = q.z as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registration_shifts_a_plane_by_the_baseline_disparity() {
        // Same intrinsics; colour_from_depth translates by +0.1 m in x. A plane at 2 m
        // moves by fx * 0.1 / 2 = 2 px to the right in the colour image.
        let k = Intrinsics::new(40.0, 40.0, 9.5, 7.5);
        let depth = vec![2.0f32; 20 * 16];
        let mut t = Matrix4::identity();
        t[(0, 3)] = 0.1;
        let rays = DepthRays::Pinhole(k);
        let reg = register_depth(&depth, (20, 16), &rays, &t, &k, (20, 16));
        for i in 0..16 {
            for j in 0..20 {
                let expect = if j >= 2 { 2.0 } else { 0.0 };
                assert_eq!(reg[i * 20 + j], expect, "({i},{j})");
            }
        }
        // A nearer occluder wins where it lands on the same pixel: (row 5, column 10)
        // at 1 m lands at u = 9.5 + 40 * (0.5 / 40 + 0.1) = 14.
        let mut with_box = depth.clone();
        with_box[5 * 20 + 10] = 1.0;
        let reg = register_depth(&with_box, (20, 16), &rays, &t, &k, (20, 16));
        assert_eq!(reg[5 * 20 + 14], 1.0);
    }

    #[test]
    fn a_ray_table_of_the_pinhole_rays_registers_identically() {
        let (w, h) = (12, 10);
        let k = Intrinsics::new(4.0, 8.0, 5.5, 4.5); // rays exact in f32
        let depth: Vec<f32> = (0..w * h).map(|i| if i % 7 == 0 { 0.0 } else { 1.0 + (i % 5) as f32 * 0.3 }).collect();
        let mut t = Matrix4::identity();
        t[(0, 3)] = -0.05;
        t[(1, 3)] = 0.02;
        let kc = Intrinsics::new(5.0, 5.0, 9.5, 7.5);
        let pin = register_depth(&depth, (w, h), &DepthRays::Pinhole(k), &t, &kc, (20, 16));
        // The table as the SDK would store it: y up, flipped on reading.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("DepthToCameraTable.raw");
        let bytes: Vec<u8> = (0..w * h)
            .flat_map(|p| {
                let (i, j) = (p / w, p % w);
                let (x, y) = ((j as f64 - k.cx) / k.fx, (i as f64 - k.cy) / k.fy);
                [(x as f32).to_le_bytes(), (-y as f32).to_le_bytes()].concat()
            })
            .collect();
        std::fs::write(&path, &bytes).unwrap();
        let table = DepthRays::read_table(&path, w, h, true).unwrap();
        assert_eq!(register_depth(&depth, (w, h), &table, &t, &kc, (20, 16)), pin);
        assert!(pin.iter().filter(|d| **d > 0.0).count() > 30);
        std::fs::write(&path, &bytes[..100]).unwrap();
        let e = DepthRays::read_table(&path, w, h, true).unwrap_err().to_string();
        assert!(e.contains("DepthToCameraTable.raw") && e.contains("needs 960 bytes"), "{e}");
    }
}
