//! Small JPEG previews of stored frames, for the dashboard's retrieval view.

use image::codecs::jpeg::JpegEncoder;
use image::RgbImage;

/// JPEG quality of thumbnails: small files (~2–4 KB at 128 px) that still show the scene.
pub const JPEG_QUALITY: u8 = 80;

/// The size of `img`'s thumbnail: the longest side `max_side` (never larger than the image),
/// the aspect ratio kept, each side at least 1 pixel.
pub fn thumbnail_size(width: u32, height: u32, max_side: u32) -> (u32, u32) {
    let longest = width.max(height);
    if longest <= max_side || longest == 0 {
        return (width, height);
    }
    let scale = f64::from(max_side) / f64::from(longest);
    let side = |x: u32| ((f64::from(x) * scale).round() as u32).clamp(1, max_side);
    (side(width), side(height))
}

/// `img` downscaled (area-averaged) to [`thumbnail_size`] and encoded as JPEG.
pub fn thumbnail_jpeg(img: &RgbImage, max_side: u32) -> Result<Vec<u8>, image::ImageError> {
    let (w, h) = thumbnail_size(img.width(), img.height(), max_side);
    let mut out = Vec::new();
    let encoder = JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY);
    if (w, h) == img.dimensions() {
        img.write_with_encoder(encoder)?;
    } else {
        image::imageops::thumbnail(img, w, h).write_with_encoder(encoder)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn longest_side_is_capped_and_aspect_kept() {
        assert_eq!(thumbnail_size(640, 480, 128), (128, 96));
        assert_eq!(thumbnail_size(480, 640, 128), (96, 128));
        assert_eq!(thumbnail_size(48, 40, 128), (48, 40), "never upscaled");
        assert_eq!(thumbnail_size(1000, 3, 100), (100, 1), "at least one pixel");
    }

    #[test]
    fn thumbnail_decodes_to_its_size_and_colour() {
        let img = RgbImage::from_pixel(300, 200, image::Rgb([200, 40, 90]));
        let jpeg = thumbnail_jpeg(&img, 120).unwrap();
        let back = image::load_from_memory(&jpeg).unwrap().into_rgb8();
        assert_eq!(back.dimensions(), (120, 80));
        let p = back.get_pixel(60, 40);
        for (a, b) in p.0.iter().zip([200u8, 40, 90]) {
            assert!(a.abs_diff(b) <= 4, "{p:?}");
        }
    }
}
