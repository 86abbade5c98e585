//! Building blocks of the MobileRGBD reader (issue 7, in progress): the Kinect v2
//! colour stream's YUY2 frames, the raw 16-bit depth stream, and depth-to-colour
//! registration. The reader of the recording layout itself is not written yet.

use std::path::Path;

use nalgebra::{Matrix4, Vector4};

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// Bytes of one 1920x1080 YUY2 colour frame.
pub const MOBILERGBD_COLOUR_FRAME_BYTES: usize = 1920 * 1080 * 2;
/// Bytes of one 512x424 16-bit depth frame.
pub const MOBILERGBD_DEPTH_FRAME_BYTES: usize = 512 * 424 * 2;

/// Converts packed YUY2 (`Y0 U Y1 V` per pixel pair, BT.601 limited range) to planar RGB
/// in [0, 1], `[3, height, width]`.
pub fn yuy2_to_rgb(bytes: &[u8], width: usize, height: usize) -> Vec<f32> {
    assert!(width % 2 == 0, "YUY2 needs an even width, got {width}");
    assert_eq!(bytes.len(), width * height * 2, "YUY2 frame of {width}x{height} needs {} bytes", width * height * 2);
    let n = width * height;
    let mut out = vec![0f32; 3 * n];
    for (pair, px) in bytes.chunks_exact(4).enumerate() {
        let (y0, u, y1, v) = (px[0] as f32, px[1] as f32 - 128.0, px[2] as f32, px[3] as f32 - 128.0);
        for (k, y) in [y0, y1].into_iter().enumerate() {
            let c = 1.164 * (y - 16.0);
            let rgb = [c + 1.596 * v, c - 0.392 * u - 0.813 * v, c + 2.017 * u];
            let i = 2 * pair + k;
            for ch in 0..3 {
                out[ch * n + i] = (rgb[ch] / 255.0).clamp(0.0, 1.0);
            }
        }
    }
    out
}

/// Reads frame `index` of a raw stream of fixed-size frames; a file too short for it is
/// an error naming the file, the frame and the sizes.
pub fn read_raw_frame(path: &Path, index: usize, frame_bytes: usize) -> Result<Vec<u8>> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len() as usize;
    let need = (index + 1) * frame_bytes;
    if len < need {
        return Err(Error::format(path, format!("frame {index} needs {need} bytes ({frame_bytes} a frame), the file has {len}")));
    }
    f.seek(SeekFrom::Start((index * frame_bytes) as u64)).map_err(|e| Error::io(path, e))?;
    let mut buf = vec![0u8; frame_bytes];
    f.read_exact(&mut buf).map_err(|e| Error::io(path, e))?;
    Ok(buf)
}

/// Registers a depth map into the colour camera: each depth pixel is back-projected
/// with `k_depth`, moved by `colour_from_depth`, projected with `k_colour` onto the
/// nearest colour pixel; where several land on one pixel the nearest wins (z-buffer).
/// Holes stay 0. Depth is the colour camera's z, metres.
pub fn register_depth(
    depth_m: &[f32],
    depth_size: (usize, usize),
    k_depth: &Intrinsics,
    colour_from_depth: &Matrix4<f64>,
    k_colour: &Intrinsics,
    colour_size: (usize, usize),
) -> Vec<f32> {
    let (dw, dh) = depth_size;
    let (cw, ch) = colour_size;
    assert_eq!(depth_m.len(), dw * dh, "depth map size");
    let mut out = vec![0f32; cw * ch];
    for i in 0..dh {
        for j in 0..dw {
            let d = depth_m[i * dw + j] as f64;
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let p = Vector4::new((j as f64 - k_depth.cx) / k_depth.fx * d, (i as f64 - k_depth.cy) / k_depth.fy * d, d, 1.0);
            let q = colour_from_depth * p;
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
    fn yuy2_known_colours() {
        // Two pixels: black (Y 16) and white (Y 235), neutral chroma; then a red pair
        // (BT.601 limited: Y 81, U 90, V 240).
        let bytes = [16, 128, 235, 128, 81, 90, 81, 240];
        let rgb = yuy2_to_rgb(&bytes, 2, 2);
        let px = |i: usize| [rgb[i], rgb[4 + i], rgb[8 + i]];
        assert_eq!(px(0), [0.0, 0.0, 0.0]);
        assert!(px(1).iter().all(|c| (c - 1.0).abs() < 0.01), "{:?}", px(1));
        let red = px(2);
        assert!(red[0] > 0.95 && red[1] < 0.05 && red[2] < 0.05, "{red:?}");
    }

    #[test]
    fn short_raw_streams_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("depth.raw");
        std::fs::write(&p, vec![1u8; 10]).unwrap();
        assert_eq!(read_raw_frame(&p, 1, 4).unwrap(), vec![1u8; 4]);
        let e = read_raw_frame(&p, 2, 4).unwrap_err().to_string();
        assert!(e.contains("depth.raw") && e.contains("frame 2 needs 12 bytes"), "{e}");
    }

    #[test]
    fn registration_shifts_a_plane_by_the_baseline_disparity() {
        // Same intrinsics; the depth camera sits 0.1 m to the right of the colour one
        // (colour_from_depth translates by +0.1 m in x). A plane at 2 m moves by
        // fx * 0.1 / 2 = 2 px to the right in the colour image.
        let k = Intrinsics::new(40.0, 40.0, 9.5, 7.5);
        let depth = vec![2.0f32; 20 * 16];
        let mut t = Matrix4::identity();
        t[(0, 3)] = 0.1;
        let reg = register_depth(&depth, (20, 16), &k, &t, &k, (20, 16));
        for i in 0..16 {
            for j in 0..20 {
                let expect = if j >= 2 { 2.0 } else { 0.0 };
                assert_eq!(reg[i * 20 + j], expect, "({i},{j})");
            }
        }
        // A nearer occluder wins where it lands on the same pixel.
        let mut with_box = depth.clone();
        with_box[5 * 20 + 10] = 1.0; // lands at u = 9.5 + 40*(0.5/40*1 + 0.1)/1 = 14
        let reg = register_depth(&with_box, (20, 16), &k, &t, &k, (20, 16));
        assert_eq!(reg[5 * 20 + 14], 1.0);
    }
}
