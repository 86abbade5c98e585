//! The Kinect v2 recording SDK's raw streams: YUY2 colour frames, 16-bit depth frames,
//! both stored back to back in one `.raw` file, and their `.timestamp` index files.

use std::path::Path;

use crate::error::{Error, Result};

/// Converts packed YUY2 (`Y0 U Y1 V` per pixel pair, BT.601 limited range) to planar RGB
/// in [0, 1], `[3, height, width]`. `bytes` must hold `width * height * 2` bytes and
/// `width` must be even (checked by the callers, which know the file to name).
pub fn yuy2_to_rgb(bytes: &[u8], width: usize, height: usize) -> Vec<f32> {
    debug_assert!(width.is_multiple_of(2) && bytes.len() == width * height * 2);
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

/// Decodes little-endian u16 depth in millimetres to metres (0 stays 0 = no measurement).
pub fn depth_mm_to_m(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]) as f32 / 1000.0).collect()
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

/// One line of a `.timestamp` file: when a frame was captured and which frame it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedFrame {
    /// Capture time, seconds (`<sec>.<ms>` of the recorder's clock).
    pub timestamp_s: f64,
    /// The recorder's frame number.
    pub frame: u64,
    /// Position of the frame in the `.raw` file: `frame` minus the first line's frame.
    pub position: usize,
}

/// Reads a `.timestamp` file: one `<sec>.<ms> <frame index>` line per frame, the first
/// line giving the starting frame (its frame is at position 0 of the `.raw` file).
/// Errors name the file and line: not two fields, a bad number, a timestamp earlier than
/// the previous line's, or a frame number not above the previous one.
pub fn read_timestamps(path: &Path) -> Result<Vec<StampedFrame>> {
    let lines = crate::data::reader::read_text_lines(path)?;
    let mut out: Vec<StampedFrame> = Vec::with_capacity(lines.len());
    for (n, text) in &lines {
        let fields: Vec<&str> = text.split_whitespace().collect();
        let [t, f] = fields.as_slice() else {
            return Err(Error::format_at(path, *n, format!("expected \"<sec>.<ms> <frame index>\", found {} fields", fields.len())));
        };
        let timestamp_s = t
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| Error::format_at(path, *n, format!("{t:?} is not a timestamp in seconds")))?;
        let frame = f.parse::<u64>().map_err(|_| Error::format_at(path, *n, format!("{f:?} is not a frame index")))?;
        if let Some(prev) = out.last() {
            if timestamp_s < prev.timestamp_s {
                return Err(Error::format_at(
                    path,
                    *n,
                    format!("timestamp {t} is earlier than the previous line's {:.3}: lines out of order", prev.timestamp_s),
                ));
            }
            if frame <= prev.frame {
                return Err(Error::format_at(path, *n, format!("frame {frame} does not follow the previous line's frame {}", prev.frame)));
            }
        }
        let position = match out.first() {
            Some(first) => (frame - first.frame) as usize,
            None => 0,
        };
        out.push(StampedFrame { timestamp_s, frame, position });
    }
    if out.is_empty() {
        return Err(Error::format(path, "no timestamp lines"));
    }
    Ok(out)
}

/// For each time in `times`, the index into `candidates` (sorted by time) of the nearest
/// one within `tolerance_s`, if any.
pub fn pair_nearest(times: &[f64], candidates: &[f64], tolerance_s: f64) -> Vec<Option<usize>> {
    times.iter().map(|&t| crate::data::reader::nearest_in_time(candidates, t, tolerance_s, |c| *c)).collect()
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
    fn timestamps_parse_and_reject_disorder() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("video.timestamp");
        std::fs::write(&p, "1400000000.100 17\n1400000000.133 18\n1400000000.200 20\n").unwrap();
        let t = read_timestamps(&p).unwrap();
        assert_eq!(t.iter().map(|s| s.position).collect::<Vec<_>>(), [0, 1, 3]);
        assert!((t[1].timestamp_s - t[0].timestamp_s - 0.033).abs() < 1e-6);
        std::fs::write(&p, "10.100 1\n10.050 2\n").unwrap();
        let e = read_timestamps(&p).unwrap_err().to_string();
        assert!(e.contains("video.timestamp:2") && e.contains("out of order"), "{e}");
        std::fs::write(&p, "10.100 5\n10.200 5\n").unwrap();
        let e = read_timestamps(&p).unwrap_err().to_string();
        assert!(e.contains("video.timestamp:2") && e.contains("does not follow"), "{e}");
        std::fs::write(&p, "10.100\n").unwrap();
        assert!(read_timestamps(&p).unwrap_err().to_string().contains("video.timestamp:1"));
    }

    #[test]
    fn nearest_pairing_respects_the_tolerance() {
        let depth = [0.0, 0.034, 0.066, 0.5];
        let pairs = pair_nearest(&[0.001, 0.030, 0.070, 0.3, 0.52, 0.6], &depth, 0.033);
        assert_eq!(pairs, [Some(0), Some(1), Some(2), None, Some(3), None]);
    }
}
