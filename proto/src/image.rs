//! Image payloads on the wire: JPEG or PNG bytes with their declared size.
//!
//! The declared width and height let a receiver refuse an image before decoding it; decoding
//! checks that the bytes are an image of the declared kind and size, so a mislabelled or
//! truncated frame is an error and never reaches the planner.

use serde::{Deserialize, Serialize};

/// Largest width or height accepted from the wire. The policy uses 128×128; operators' camera
/// streams may be larger, but nothing sensible is over 4K.
pub const MAX_SIDE: u32 = 4096;
/// Largest encoded image accepted from the wire, in bytes.
pub const MAX_IMAGE_BYTES: usize = 8 * 1024 * 1024;

/// How an [`ImagePayload`]'s bytes are compressed; `"jpeg"` or `"png"` on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageEncoding {
    /// Lossy, small: observations and camera frames.
    Jpeg,
    /// Lossless: memory-slot crops and tests that compare pixels exactly.
    Png,
}

/// An encoded RGB image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImagePayload {
    /// What `data` claims to be; [`ImagePayload::decode`] holds it to that.
    pub encoding: ImageEncoding,
    /// Declared width in pixels, 1..=[`MAX_SIDE`].
    pub width: u32,
    /// Declared height in pixels, 1..=[`MAX_SIDE`].
    pub height: u32,
    /// The encoded file bytes (MessagePack `bin` on the wire), at most [`MAX_IMAGE_BYTES`].
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// Why an image was refused or could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    /// A declared side of 0 or over [`MAX_SIDE`].
    #[error("image size {width}x{height} is outside 1..={MAX_SIDE} per side")]
    BadSize {
        /// Declared width in pixels.
        width: u32,
        /// Declared height in pixels.
        height: u32,
    },
    /// More than [`MAX_IMAGE_BYTES`] of encoded data; carries the length.
    #[error("image payload of {0} bytes exceeds {MAX_IMAGE_BYTES}")]
    TooLarge(usize),
    /// The bytes do not decode as the declared encoding (garbage, truncated, mislabelled).
    #[error("image bytes are not a valid {encoding:?}: {reason}")]
    NotAnImage {
        /// The encoding the payload declared.
        encoding: ImageEncoding,
        /// The decoder's reason.
        reason: String,
    },
    /// The image's header gives another size than the payload declared.
    #[error("image declares {declared:?} but decodes as {actual:?}")]
    SizeMismatch {
        /// `(width, height)` the payload declared.
        declared: (u32, u32),
        /// `(width, height)` in the image header.
        actual: (u32, u32),
    },
    /// [`ImagePayload::encode`] was given a pixel buffer that is not `width × height × 3` bytes.
    #[error("raw RGB buffer of {len} bytes does not match {width}x{height}x3")]
    BadRawLength {
        /// Bytes given.
        len: usize,
        /// Width asked for.
        width: u32,
        /// Height asked for.
        height: u32,
    },
    /// The JPEG or PNG encoder failed; carries its reason.
    #[error("encoding failed: {0}")]
    Encode(String),
}

/// A decoded RGB8 image, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb8 {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width × height × 3` bytes, R G B per pixel, top row first.
    pub pixels: Vec<u8>,
}

impl ImagePayload {
    /// Encodes raw RGB8 pixels. JPEG quality is 90: enough for the policy at 128×128.
    pub fn encode(encoding: ImageEncoding, width: u32, height: u32, rgb: &[u8]) -> Result<Self, ImageError> {
        check_side(width, height)?;
        if rgb.len() != width as usize * height as usize * 3 {
            return Err(ImageError::BadRawLength { len: rgb.len(), width, height });
        }
        let mut data = Vec::new();
        let result = match encoding {
            ImageEncoding::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut data, 90).encode(
                rgb,
                width,
                height,
                image::ExtendedColorType::Rgb8,
            ),
            ImageEncoding::Png => {
                use image::ImageEncoder;
                image::codecs::png::PngEncoder::new(&mut data).write_image(
                    rgb,
                    width,
                    height,
                    image::ExtendedColorType::Rgb8,
                )
            }
        };
        result.map_err(|e| ImageError::Encode(e.to_string()))?;
        Ok(ImagePayload { encoding, width, height, data })
    }

    /// Cheap checks that need no decoding: declared size and byte count.
    pub fn validate(&self) -> Result<(), ImageError> {
        check_side(self.width, self.height)?;
        if self.data.len() > MAX_IMAGE_BYTES {
            return Err(ImageError::TooLarge(self.data.len()));
        }
        Ok(())
    }

    /// Decodes to RGB8, checking the declared encoding and size.
    pub fn decode(&self) -> Result<Rgb8, ImageError> {
        self.validate()?;
        let format = match self.encoding {
            ImageEncoding::Jpeg => image::ImageFormat::Jpeg,
            ImageEncoding::Png => image::ImageFormat::Png,
        };
        let not_image =
            |e: image::ImageError| ImageError::NotAnImage { encoding: self.encoding, reason: e.to_string() };
        let mut reader = image::ImageReader::with_format(std::io::Cursor::new(&self.data), format);
        // Refuse decompression bombs: the header's size must already match before pixels are read.
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_SIDE);
        limits.max_image_height = Some(MAX_SIDE);
        reader.limits(limits);
        let (w, h) = reader.into_dimensions().map_err(not_image)?;
        if (w, h) != (self.width, self.height) {
            return Err(ImageError::SizeMismatch { declared: (self.width, self.height), actual: (w, h) });
        }
        let img = image::load_from_memory_with_format(&self.data, format).map_err(not_image)?;
        Ok(Rgb8 { width: w, height: h, pixels: img.into_rgb8().into_raw() })
    }
}

fn check_side(width: u32, height: u32) -> Result<(), ImageError> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(ImageError::BadSize { width, height });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> Vec<u8> {
        (0..w * h).flat_map(|i| [(i % 256) as u8, (i / 7 % 256) as u8, 128]).collect()
    }

    #[test]
    fn png_round_trips_exactly() {
        let rgb = gradient(16, 8);
        let p = ImagePayload::encode(ImageEncoding::Png, 16, 8, &rgb).unwrap();
        assert_eq!(p.decode().unwrap().pixels, rgb);
    }

    #[test]
    fn jpeg_decodes_to_declared_size() {
        let p = ImagePayload::encode(ImageEncoding::Jpeg, 32, 24, &gradient(32, 24)).unwrap();
        let d = p.decode().unwrap();
        assert_eq!((d.width, d.height, d.pixels.len()), (32, 24, 32 * 24 * 3));
    }

    #[test]
    fn lies_and_garbage_are_errors() {
        let mut p = ImagePayload::encode(ImageEncoding::Png, 16, 8, &gradient(16, 8)).unwrap();
        p.width = 17;
        assert!(matches!(p.decode(), Err(ImageError::SizeMismatch { .. })));
        p.width = 16;
        p.encoding = ImageEncoding::Jpeg;
        assert!(matches!(p.decode(), Err(ImageError::NotAnImage { .. })));
        let junk = ImagePayload { encoding: ImageEncoding::Png, width: 4, height: 4, data: vec![1, 2, 3] };
        assert!(matches!(junk.decode(), Err(ImageError::NotAnImage { .. })));
        let huge = ImagePayload { encoding: ImageEncoding::Png, width: 100_000, height: 4, data: vec![] };
        assert!(matches!(huge.decode(), Err(ImageError::BadSize { .. })));
        assert!(matches!(
            ImagePayload::encode(ImageEncoding::Png, 4, 4, &[0; 5]),
            Err(ImageError::BadRawLength { .. })
        ));
    }

    #[test]
    fn truncated_png_is_an_error() {
        let p = ImagePayload::encode(ImageEncoding::Png, 16, 8, &gradient(16, 8)).unwrap();
        let cut = ImagePayload { data: p.data[..p.data.len() / 2].to_vec(), ..p };
        assert!(cut.decode().is_err());
    }
}
