//! Coloured point clouds as binary PLY (read by MeshLab, CloudCompare, Open3D, Blender).
//! The format is a short text header and packed records, written here directly: no
//! crate is needed for that.

use std::path::Path;

use crate::error::Result;

/// Writes points (metres, in the camera frame: x right, y down, z forward) with 8-bit
/// colours as `binary_little_endian` PLY, atomically.
pub fn write_ply(path: &Path, points: &[[f32; 3]], colours: &[[u8; 3]]) -> Result<()> {
    assert_eq!(points.len(), colours.len(), "one colour per point");
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment indoor-geonet depth point cloud, camera frame (x right, y down, z forward), metres\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    let mut bytes = header.into_bytes();
    bytes.reserve(points.len() * 15);
    for (p, c) in points.iter().zip(colours) {
        for v in p {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(c);
    }
    super::write_atomic(path, |w| w.write_all(&bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_and_records() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.ply");
        write_ply(&p, &[[1.0, 2.0, 3.0], [0.5, -1.0, 2.0]], &[[255, 0, 0], [0, 0, 255]]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        let end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(text.contains("element vertex 2"));
        assert_eq!(bytes.len() - end, 2 * 15);
        assert_eq!(f32::from_le_bytes(bytes[end + 8..end + 12].try_into().unwrap()), 3.0);
        assert_eq!(bytes[end + 12], 255);
    }
}
