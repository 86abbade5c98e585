//! Depth maps: float `.npy` in metres and 16-bit PNG with a scale.

use std::path::Path;

use crate::error::{Error, Result};

/// A depth map in metres; 0 or a non-finite value marks a pixel without depth.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Row-major `[height, width]` depths, metres (camera z).
    pub data_m: Vec<f32>,
}

/// The largest value a 16-bit depth PNG holds, in its units (0 means no depth).
pub const DEPTH_PNG_MAX_UNITS: f64 = 65535.0;

/// Whether `d` (metres) is a depth at all: finite and positive (0 and non-finite mean
/// "no depth" in every map the project reads or writes).
pub fn is_valid_depth(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

impl DepthMap {
    /// Whether any pixel holds a valid depth ([`is_valid_depth`]).
    pub fn has_valid_pixel(&self) -> bool {
        self.data_m.iter().any(|&d| is_valid_depth(d))
    }
}

/// Reads a depth map by extension: `.npy` (float, metres) or `.png` (16-bit,
/// `png_units_per_m` units per metre, e.g. 1000 for millimetres, 5000 for TUM RGB-D).
pub fn read_depth(path: &Path, png_units_per_m: f64) -> Result<DepthMap> {
    match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() {
        Some("npy") => read_depth_npy(path),
        Some("png") => read_depth_png(path, png_units_per_m),
        _ => Err(Error::format(path, "expected a depth map ending in .npy (float32 metres) or .png (16-bit)")),
    }
}

/// Reads a float32 (or float64) `.npy` array in C order; returns its shape and values.
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| Error::format(path, format!("not a valid .npy file: {e}")))?;
    if npy.order() != npyz::Order::C {
        return Err(Error::format(path, "Fortran-ordered arrays are not supported; save with numpy.ascontiguousarray"));
    }
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let expected: usize = shape.iter().product();
    let data = match npy.try_data::<f32>() {
        Ok(reader) => reader.into_iter().collect::<std::io::Result<Vec<f32>>>(),
        Err(npy) => match npy.try_data::<f64>() {
            Ok(reader) => reader.into_iter().map(|v| v.map(|v| v as f32)).collect(),
            Err(npy) => return Err(Error::format(path, format!("expected a float32 array, found dtype {}", npy.dtype().descr()))),
        },
    }
    .map_err(|e| Error::format(path, format!("truncated or unreadable data: {e}")))?;
    if data.len() != expected {
        return Err(Error::format(path, format!("shape {shape:?} needs {expected} values, found {}", data.len())));
    }
    Ok((shape, data))
}

/// Reads a float `.npy` depth map `[H, W]` (or `[1, H, W]`) in metres.
pub fn read_depth_npy(path: &Path) -> Result<DepthMap> {
    let (shape, data_m) = read_npy_f32(path)?;
    let (height, width) = match shape.as_slice() {
        [h, w] | [1, h, w] => (*h, *w),
        _ => return Err(Error::format(path, format!("expected a depth map of shape [H, W], found {shape:?}"))),
    };
    if height == 0 || width == 0 {
        return Err(Error::format(path, "the depth map is empty"));
    }
    Ok(DepthMap { width, height, data_m })
}

/// Checks a depth PNG's units per metre, given by the option `option`: positive and
/// finite.
pub fn check_units_per_m(option: &str, units_per_m: f64) -> Result<()> {
    if !(units_per_m > 0.0 && units_per_m.is_finite()) {
        return Err(Error::invalid(option, format!("must be a positive number of units per metre, found {units_per_m}")));
    }
    Ok(())
}

/// Reads a 16-bit grey PNG depth map with `units_per_m` units per metre; 0 stays 0
/// (no depth). An incomplete or damaged PNG is an error naming the file. Commands whose option is not `--depth-scale` check it first with
/// [`check_units_per_m`].
pub fn read_depth_png(path: &Path, units_per_m: f64) -> Result<DepthMap> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    read_depth_png_bytes(path, bytes, units_per_m)
}

/// [`read_depth_png`] of bytes already read from `path` (which only labels errors).
pub fn read_depth_png_bytes(path: &Path, bytes: Vec<u8>, units_per_m: f64) -> Result<DepthMap> {
    check_units_per_m("--depth-scale", units_per_m)?;
    let img = match super::image::decode_complete_bytes(path, bytes)? {
        image::DynamicImage::ImageLuma16(g) => g,
        other => {
            return Err(Error::format(path, format!("expected a 16-bit single-channel PNG depth map, found {:?}", other.color())));
        }
    };
    let (width, height) = (img.width() as usize, img.height() as usize);
    let data_m = img.into_raw().into_iter().map(|v| (v as f64 / units_per_m) as f32).collect();
    Ok(DepthMap { width, height, data_m })
}

/// Writes a depth map as a float32 `.npy` `[H, W]` in metres, atomically.
pub fn write_depth_npy(path: &Path, depth: &DepthMap) -> Result<()> {
    write_npy_f32(path, &[depth.height, depth.width], &depth.data_m)
}

/// Writes `data` as a float32 C-order `.npy` array of shape `shape`, atomically.
///
/// # Panics
/// If `data` does not hold `shape`'s element count.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    assert_eq!(shape.iter().product::<usize>(), data.len(), "npy shape and data disagree");
    let mut bytes = Vec::new();
    {
        use npyz::WriterBuilder;
        let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        let mut writer =
            npyz::WriteOptions::new().default_dtype().shape(&shape).writer(&mut bytes).begin_nd().map_err(|e| Error::io(path, e))?;
        writer.extend(data.iter().copied()).map_err(|e| Error::io(path, e))?;
        writer.finish().map_err(|e| Error::io(path, e))?;
    }
    super::write_atomic(path, |w| w.write_all(&bytes))
}

/// Writes a depth map as a 16-bit PNG with `units_per_m` units per metre (rounded);
/// pixels without depth are written as 0. Atomic. Returns the number of pixels whose
/// depth 16 bits cannot hold in these units (beyond 65535 units): they are written as
/// 0, "no depth", since a clamped value would read back as a valid, wrong depth.
pub fn write_depth_png(path: &Path, depth: &DepthMap, units_per_m: f64) -> Result<usize> {
    let mut bytes = Vec::with_capacity(depth.data_m.len() * 2);
    let mut out_of_range = 0;
    for &d in &depth.data_m {
        let units = (d as f64 * units_per_m).round();
        let v = match is_valid_depth(d) {
            true if units <= DEPTH_PNG_MAX_UNITS => units as u16,
            true => {
                out_of_range += 1;
                0
            }
            false => 0,
        };
        bytes.extend_from_slice(&v.to_ne_bytes()); // the image crate takes 16-bit samples in native order
    }
    super::image::write_png(path, &bytes, depth.width, depth.height, image::ExtendedColorType::L16)?;
    Ok(out_of_range)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> DepthMap {
        DepthMap { width: 3, height: 2, data_m: vec![0.0, 1.25, 2.5, 3.0, 0.001, 10.0] }
    }

    #[test]
    fn npy_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.npy");
        write_depth_npy(&p, &sample()).unwrap();
        assert_eq!(read_depth(&p, 1000.0).unwrap(), sample());
    }

    #[test]
    fn far_depth_is_kept_at_kitti_units_and_dropped_not_clamped_at_millimetres() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        let far = DepthMap { width: 2, height: 1, data_m: vec![70.0, 3.0] };
        assert_eq!(write_depth_png(&p, &far, 256.0).unwrap(), 0);
        let back = read_depth(&p, 256.0).unwrap();
        assert!((back.data_m[0] - 70.0).abs() < 0.5 / 256.0 && (back.data_m[1] - 3.0).abs() < 0.5 / 256.0, "{:?}", back.data_m);
        assert_eq!(write_depth_png(&p, &far, 1000.0).unwrap(), 1, "70 m is 70000 mm, beyond 16 bits");
        assert_eq!(read_depth(&p, 1000.0).unwrap().data_m, vec![0.0, 3.0], "written as no depth, not 65.535 m");
    }

    #[test]
    fn png_round_trip_in_millimetres() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        write_depth_png(&p, &sample(), 1000.0).unwrap();
        let back = read_depth(&p, 1000.0).unwrap();
        for (a, b) in back.data_m.iter().zip(&sample().data_m) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn bad_depth_files_are_refused_with_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("short.npy");
        let mut bytes = Vec::new();
        write_depth_npy(&dir.path().join("ok.npy"), &sample()).unwrap();
        bytes.extend_from_slice(&std::fs::read(dir.path().join("ok.npy")).unwrap());
        bytes.truncate(bytes.len() - 5);
        std::fs::write(&p, &bytes).unwrap();
        let e = read_depth(&p, 1000.0).unwrap_err().to_string();
        assert!(e.contains("short.npy"), "{e}");
        // An 8-bit PNG is not a depth map.
        let p8 = dir.path().join("rgb.png");
        super::super::write_rgb(&p8, &[0.5; 12], 2, 2).unwrap();
        let e = read_depth(&p8, 1000.0).unwrap_err().to_string();
        assert!(e.contains("rgb.png") && e.contains("16-bit"), "{e}");
        let e = read_depth(&dir.path().join("d.exr"), 1000.0).unwrap_err().to_string();
        assert!(e.contains("d.exr"), "{e}");
    }
}
