//! Pinhole intrinsics.

use burn::tensor::{DType, Device, Tensor, TensorData};
use nalgebra::Matrix3;

use crate::error::{Error, Result};

/// Pinhole intrinsics in pixels of the image they belong to (pixel centres at integer
/// coordinates, see the module docs of [`crate::geometry`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// Intrinsics from focal lengths and principal point, all in pixels.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self { fx, fy, cx, cy }
    }

    /// Parses `"fx fy cx cy"` (whitespace or comma separated, pixels).
    ///
    /// `field` names the option or file the text came from, for the error message.
    pub fn parse(text: &str, field: &str) -> Result<Self> {
        let values = parse_numbers(text, field)?;
        if values.len() != 4 {
            return Err(Error::invalid(field, format!("expected 4 numbers \"fx fy cx cy\", found {}: {text:?}", values.len())));
        }
        let k = Self::new(values[0], values[1], values[2], values[3]);
        if !(k.fx > 0.0 && k.fy > 0.0) {
            return Err(Error::invalid(field, format!("focal lengths must be positive, found fx={} fy={}", k.fx, k.fy)));
        }
        Ok(k)
    }

    /// The intrinsics after resizing the image by `sx` horizontally and `sy` vertically
    /// (new width = sx * old width), with the exact pixel-footprint mapping
    /// `x_new = (x_old + 0.5) * sx - 0.5` that area and half-pixel bilinear resizing use.
    pub fn resized(&self, sx: f64, sy: f64) -> Self {
        Self { fx: self.fx * sx, fy: self.fy * sy, cx: (self.cx + 0.5) * sx - 0.5, cy: (self.cy + 0.5) * sy - 0.5 }
    }

    /// The intrinsics after cropping the image to start at column `x0`, row `y0`.
    pub fn cropped(&self, x0: f64, y0: f64) -> Self {
        Self { fx: self.fx, fy: self.fy, cx: self.cx - x0, cy: self.cy - y0 }
    }

    /// The intrinsics of the image mirrored left to right (`width` pixels wide): column
    /// `u` becomes `width - 1 - u`, so `cx -> width - 1 - cx`. Points keep `fx`; a
    /// camera-frame point `(x, y, z)` is then seen at the mirror pixel of `(-x, y, z)`.
    pub fn mirrored(&self, width: usize) -> Self {
        Self { fx: self.fx, fy: self.fy, cx: (width as f64 - 1.0) - self.cx, cy: self.cy }
    }

    /// The intrinsics at pyramid scale `k` (image H/2^k x W/2^k): fx, fy, cx and cy
    /// divided by 2^k, as the SPEC (and GeoNet) pin it.
    pub fn at_scale(&self, k: usize) -> Self {
        let s = 1.0 / (1u64 << k) as f64;
        Self { fx: self.fx * s, fy: self.fy * s, cx: self.cx * s, cy: self.cy * s }
    }

    /// The 3x3 matrix `K = [[fx,0,cx],[0,fy,cy],[0,0,1]]`.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The nine entries of `K`, row-major (the GeoNet `_cam.txt` order).
    pub fn to_row_major(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// `K` repeated over a batch.
    ///
    /// # Shapes
    /// - output: `[batch, 3, 3]`
    pub fn to_tensor(&self, batch: usize, device: &Device, dtype: DType) -> Tensor<3> {
        let data: Vec<f64> = (0..batch).flat_map(|_| self.to_row_major()).collect();
        Tensor::from_data(TensorData::new(data, [batch, 3, 3]), (device, dtype))
    }

    /// Square-pixel intrinsics of a `width x height` image with a horizontal field of
    /// view of `hfov_deg` degrees and the principal point at the image centre:
    /// fx = fy = (W/2) / tan(hfov/2), cx = (W-1)/2, cy = (H-1)/2.
    pub fn from_hfov(width: usize, height: usize, hfov_deg: f64) -> Self {
        let f = width as f64 / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
        Self::new(f, f, (width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0)
    }

    /// The camera-frame point (x right, y down, z forward, metres) seen at pixel
    /// (`u` column, `v` row; centres at integers) at depth `z_m` (along the optical
    /// axis, not the ray): the host-side counterpart of [`super::backproject`].
    pub fn backproject_pixel(&self, u: f64, v: f64, z_m: f64) -> [f64; 3] {
        [(u - self.cx) / self.fx * z_m, (v - self.cy) / self.fy * z_m, z_m]
    }

    /// The pixel (`u`, `v`) where the camera-frame point `p` projects (z > 0).
    pub fn project_point(&self, p: [f64; 3]) -> (f64, f64) {
        (self.fx * p[0] / p[2] + self.cx, self.fy * p[1] / p[2] + self.cy)
    }
}

/// Parses whitespace- or comma-separated finite numbers.
pub(crate) fn parse_numbers(text: &str, field: &str) -> Result<Vec<f64>> {
    text.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| match s.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(Error::invalid(field, format!("{s:?} is not a finite number"))),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backprojected_pixels_project_back_and_hfov_sets_the_focal_length() {
        let k = Intrinsics::new(100.0, 110.0, 63.5, 47.5);
        for (u, v, z) in [(0.0, 0.0, 1.0), (63.5, 47.5, 2.0), (127.0, 3.25, 7.5)] {
            let p = k.backproject_pixel(u, v, z);
            assert_eq!(p[2], z);
            let (u2, v2) = k.project_point(p);
            assert!((u2 - u).abs() < 1e-12 && (v2 - v).abs() < 1e-12, "({u}, {v}) -> ({u2}, {v2})");
        }
        // 90 degrees: the image's half width is one focal length.
        let k = Intrinsics::from_hfov(128, 96, 90.0);
        assert!((k.fx - 64.0).abs() < 1e-9 && k.fx == k.fy && (k.cx, k.cy) == (63.5, 47.5), "{k:?}");
    }

    #[test]
    fn parse_accepts_spaces_and_commas() {
        let k = Intrinsics::parse("100, 110 63.5 47.5", "--intrinsics").unwrap();
        assert_eq!(k, Intrinsics::new(100.0, 110.0, 63.5, 47.5));
    }

    #[test]
    fn parse_rejects_bad_input() {
        let e = Intrinsics::parse("100 110 63.5", "--intrinsics").unwrap_err().to_string();
        assert!(e.contains("--intrinsics") && e.contains("found 3"), "{e}");
        assert!(Intrinsics::parse("100 x 1 2", "--intrinsics").is_err());
        assert!(Intrinsics::parse("-1 1 1 2", "--intrinsics").is_err());
    }

    #[test]
    fn resize_maps_pixel_footprints() {
        // Halving a 4-pixel-wide image: old centre x = 1.5 (the middle) stays the middle,
        // new x = 0.5 of a 2-pixel-wide image.
        let k = Intrinsics::new(10.0, 10.0, 1.5, 1.5).resized(0.5, 0.5);
        assert_eq!(k, Intrinsics::new(5.0, 5.0, 0.5, 0.5));
        let k = Intrinsics::new(10.0, 12.0, 8.0, 6.0).at_scale(2);
        assert_eq!(k, Intrinsics::new(2.5, 3.0, 2.0, 1.5));
        let k = Intrinsics::new(10.0, 12.0, 8.0, 6.0).cropped(3.0, 1.0);
        assert_eq!(k, Intrinsics::new(10.0, 12.0, 5.0, 5.0));
    }
}
