//! Whether an image file holds all of its data: decoders fill what is missing (a JPEG
//! cut short decodes as its first rows and flat grey below), so a file damaged on disk
//! or in a copy would otherwise train silently. Checked from the container's own
//! structure: a JPEG's end-of-image marker after its last scan, a PNG's chunks (each
//! one's length and CRC-32) up to its IEND chunk. Written here because neither the
//! `image` crate nor its decoders report a truncated JPEG, and `image` does not say
//! whether a PNG reached IEND.

use std::path::Path;

use crate::error::{Error, Result};

/// The PNG signature.
const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];

/// Checks that `bytes` (the contents of `path`) are a complete JPEG or PNG; other
/// formats pass unchecked. Errors name the file and what is missing.
pub fn check_complete_image(path: &Path, bytes: &[u8]) -> Result<()> {
    if bytes.starts_with(&[0xff, 0xd8]) {
        check_jpeg(bytes).map_err(|msg| Error::format(path, format!("incomplete or corrupt JPEG: {msg}")))
    } else if bytes.starts_with(&PNG_SIGNATURE) {
        check_png(bytes).map_err(|msg| Error::format(path, format!("incomplete or corrupt PNG: {msg}")))
    } else {
        Ok(())
    }
}

/// A JPEG ends its last scan with an end-of-image marker (FF D9). Inside entropy-coded
/// data an FF byte is followed by 00 or a restart marker, so the first FF D9 after the
/// last start-of-scan (FF DA) is the end of the image.
fn check_jpeg(bytes: &[u8]) -> std::result::Result<(), String> {
    let last_scan = bytes.windows(2).rposition(|w| w == [0xff, 0xda]).ok_or("no image data (no start-of-scan marker)")?;
    if bytes[last_scan..].windows(2).any(|w| w == [0xff, 0xd9]) {
        Ok(())
    } else {
        Err(format!("no end-of-image marker after its last scan: the file ends {} bytes into it (cut short?)", bytes.len() - last_scan))
    }
}

/// Walks a PNG's chunks from the signature to IEND, checking that each fits in the file
/// and that its CRC-32 (over its type and data) matches.
fn check_png(bytes: &[u8]) -> std::result::Result<(), String> {
    let mut at = PNG_SIGNATURE.len();
    loop {
        let Some(head) = bytes.get(at..at + 8) else {
            return Err(format!("the file ends at byte {at} before its IEND chunk (cut short?)"));
        };
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let kind = &head[4..8];
        let name = String::from_utf8_lossy(kind).into_owned();
        let end = at.checked_add(12).and_then(|e| e.checked_add(len)).ok_or("a chunk length past any file")?;
        let Some(chunk) = bytes.get(at + 4..end) else {
            return Err(format!("chunk {name} at byte {at} needs {len} bytes of data, the file ends first (cut short?)"));
        };
        let (typed, crc) = chunk.split_at(chunk.len() - 4);
        let stored = u32::from_be_bytes([crc[0], crc[1], crc[2], crc[3]]);
        if crc32fast::hash(typed) != stored {
            return Err(format!("chunk {name} at byte {at} fails its CRC check (damaged data)"));
        }
        if kind == b"IEND" {
            return Ok(());
        }
        at = end;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small RGB image with structure, encoded as `format`.
    fn encoded(format: image::ImageFormat) -> Vec<u8> {
        let img = image::RgbImage::from_fn(40, 30, |x, y| image::Rgb([(x * 6) as u8, (y * 8) as u8, ((x + y) * 3) as u8]));
        let mut out = std::io::Cursor::new(Vec::new());
        image::DynamicImage::ImageRgb8(img).write_to(&mut out, format).unwrap();
        out.into_inner()
    }

    #[test]
    fn complete_files_pass_and_cut_or_damaged_ones_are_named() {
        let path = Path::new("frame.x");
        for format in [image::ImageFormat::Jpeg, image::ImageFormat::Png] {
            let bytes = encoded(format);
            check_complete_image(path, &bytes).unwrap();
            // Trailing bytes after the end (some cameras append metadata) are accepted.
            let mut padded = bytes.clone();
            padded.extend_from_slice(b"trailer");
            check_complete_image(path, &padded).unwrap();
            // Cut anywhere after the header: refused, naming the file.
            for cut in [bytes.len() / 2, bytes.len() - 1] {
                let e = check_complete_image(path, &bytes[..cut]).unwrap_err().to_string();
                assert!(e.contains("frame.x") && e.contains("incomplete or corrupt"), "{format:?} cut at {cut}: {e}");
            }
        }
        // One flipped bit inside a PNG's image data fails that chunk's CRC.
        let mut png = encoded(image::ImageFormat::Png);
        let idat = png.windows(4).position(|w| w == b"IDAT").unwrap();
        png[idat + 10] ^= 0x04;
        let e = check_complete_image(path, &png).unwrap_err().to_string();
        assert!(e.contains("IDAT") && e.contains("CRC"), "{e}");
        // The `image` crate itself decodes some cut JPEGs without a word (filling the
        // missing rows): what this guards against.
        let jpeg = encoded(image::ImageFormat::Jpeg);
        let silent = (1..20).filter(|k| image::load_from_memory(&jpeg[..jpeg.len() * k / 20]).is_ok()).count();
        assert!(silent > 0, "no cut JPEG decodes");
    }
}
