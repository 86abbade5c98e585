//! 8-bit RGB images.

use std::path::Path;

use crate::error::{Error, Result};

/// An 8-bit RGB image held as planar f32 in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Planar channels `[3, height, width]` (R plane, then G, then B), values in [0, 1].
    pub data: Vec<f32>,
}

impl RgbImage {
    /// The image with values mapped from [0, 1] to [-1, 1], the networks' input range.
    pub fn to_signed(&self) -> Vec<f32> {
        self.data.iter().map(|v| v * 2.0 - 1.0).collect()
    }

    /// Interleaved 8-bit RGB (`[height, width, 3]`), values clamped and rounded.
    pub fn to_rgb8(&self) -> Vec<u8> {
        planar_to_rgb8(&self.data, self.width * self.height)
    }
}

/// Planar RGB in [0, 1] of `n` pixels as interleaved 8-bit RGB (clamped, rounded).
fn planar_to_rgb8(planar: &[f32], n: usize) -> Vec<u8> {
    (0..n).flat_map(|i| (0..3).map(move |c| to_u8(planar[c * n + i]))).collect()
}

/// Reads any 8- or 16-bit PNG or JPEG as RGB (grey is replicated, alpha dropped).
/// A JPEG or PNG that is incomplete or damaged (cut short, a failed chunk CRC) is an
/// error naming the file ([`super::check_complete_image`]), not a partly grey image.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    read_rgb_bytes(path, bytes)
}

/// [`read_rgb`] of bytes already read from `path` (which only labels errors): a caller
/// that checks a file's digest decodes the very bytes it checked.
pub fn read_rgb_bytes(path: &Path, bytes: Vec<u8>) -> Result<RgbImage> {
    let img = decode_complete_bytes(path, bytes)?.into_rgb8();
    let (width, height) = (img.width() as usize, img.height() as usize);
    let n = width * height;
    let mut data = vec![0f32; 3 * n];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * n + i] = px[c] as f32 / 255.0;
        }
    }
    Ok(RgbImage { width, height, data })
}

/// Decodes an image's bytes, read from `path` (which only labels errors), once they have
/// passed [`super::check_complete_image`].
pub(crate) fn decode_complete_bytes(path: &Path, bytes: Vec<u8>) -> Result<image::DynamicImage> {
    super::check_complete_image(path, &bytes)?;
    image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?
        .decode()
        .map_err(|e| Error::Image { path: path.to_path_buf(), source: e })
}

/// Writes planar RGB in [0, 1] (values clamped, rounded) as an 8-bit PNG, atomically.
///
/// # Shapes
/// - `planar`: `[3, height, width]`
pub fn write_rgb(path: &Path, planar: &[f32], width: usize, height: usize) -> Result<()> {
    let n = width * height;
    assert_eq!(planar.len(), 3 * n, "write_rgb: {} values for a {width}x{height} RGB image", planar.len());
    write_png(path, &planar_to_rgb8(planar, n), width, height, image::ExtendedColorType::Rgb8)
}

/// Writes a single channel in [0, 1] (clamped, rounded) as an 8-bit grey PNG, atomically.
pub fn write_gray(path: &Path, values: &[f32], width: usize, height: usize) -> Result<()> {
    assert_eq!(values.len(), width * height, "write_gray: size mismatch");
    let bytes: Vec<u8> = values.iter().map(|&v| to_u8(v)).collect();
    write_png(path, &bytes, width, height, image::ExtendedColorType::L8)
}

/// Writes interleaved 8-bit pixels (`channels` = 1 grey, 3 RGB) as a PNG, atomically.
pub fn write_png_bytes(path: &Path, bytes: &[u8], width: usize, height: usize, channels: usize) -> Result<()> {
    let color = match channels {
        1 => image::ExtendedColorType::L8,
        3 => image::ExtendedColorType::Rgb8,
        _ => panic!("write_png_bytes: {channels} channels"),
    };
    write_png(path, bytes, width, height, color)
}

pub(crate) fn write_png(path: &Path, bytes: &[u8], width: usize, height: usize, color: image::ExtendedColorType) -> Result<()> {
    use image::ImageEncoder;
    let mut encoded = Vec::new();
    image::codecs::png::PngEncoder::new(&mut encoded)
        .write_image(bytes, width as u32, height as u32, color)
        .map_err(|e| Error::Image { path: path.to_path_buf(), source: e })?;
    super::write_atomic(path, |w| w.write_all(&encoded))
}

fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_is_exact_on_8_bit_values() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.png");
        let (w, h) = (5, 3);
        let planar: Vec<f32> = (0..3 * w * h).map(|i| ((i * 17) % 256) as f32 / 255.0).collect();
        write_rgb(&path, &planar, w, h).unwrap();
        let back = read_rgb(&path).unwrap();
        assert_eq!((back.width, back.height), (w, h));
        assert_eq!(back.data, planar);
    }

    #[test]
    fn unreadable_image_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("broken.png");
        std::fs::write(&path, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let e = read_rgb(&path).unwrap_err().to_string();
        assert!(e.contains("broken.png"), "{e}");
        let e = read_rgb(&dir.path().join("missing.png")).unwrap_err().to_string();
        assert!(e.contains("missing.png"), "{e}");
    }
}
