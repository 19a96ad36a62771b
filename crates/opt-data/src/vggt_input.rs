//! VGGT's image preprocessing (`load_and_preprocess_images`, mode "crop"), so that `opt geometry`
//! sees the same tensors as the reference demo for the same files.
//!
//! Each image is converted to RGB (transparent pixels composited on white), resized to width
//! 518 with the height scaled to keep the aspect ratio and rounded to a multiple of 14 (PIL
//! bicubic: antialiased Keys kernel a = −0.5, rounded to 8 bits after each pass), centre-cropped
//! to 518 rows when taller, and scaled to [0, 1]. Images of different sizes are padded with
//! white (1.0) to the largest, centred, as the reference does.

use std::path::{Path, PathBuf};

use opt_geometry::resample::bicubic_aa_weights;
use thiserror::Error;

/// VGGT's input width.
pub const VGGT_TARGET_SIZE: usize = 518;

/// An image that cannot be prepared.
#[derive(Debug, Error)]
pub enum ImageInputError {
    /// Decoding failed.
    #[error("cannot read image {path}: {message}")]
    Decode { path: PathBuf, message: String },
    /// No images were given.
    #[error("no input images")]
    Empty,
}

/// Frames ready for the model: `data` is `[S, 3, height, width]` row-major in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedImages {
    /// Pixel values.
    pub data: Vec<f32>,
    /// Frames.
    pub frames: usize,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

/// One 8-bit resampling pass along rows (`horizontal`) or columns, PIL-style.
fn resample_u8(src: &[u8], h: usize, w: usize, out: usize, horizontal: bool) -> Vec<u8> {
    let input = if horizontal { w } else { h };
    let weights = bicubic_aa_weights(input, out);
    // The non-zero support of every output sample.
    let taps: Vec<(usize, &[f64])> = (0..out)
        .map(|o| {
            let row = &weights[o * input..(o + 1) * input];
            let first = row.iter().position(|v| *v != 0.0).unwrap_or(0);
            let last = row.iter().rposition(|v| *v != 0.0).map_or(first, |l| l + 1);
            (first, &row[first..last])
        })
        .collect();
    let (oh, ow) = if horizontal { (h, out) } else { (out, w) };
    let mut dst = vec![0u8; oh * ow * 3];
    for y in 0..oh {
        for x in 0..ow {
            let (first, row) = taps[if horizontal { x } else { y }];
            let mut acc = [0.0f64; 3];
            for (k, wgt) in row.iter().enumerate() {
                let (sy, sx) = if horizontal {
                    (y, first + k)
                } else {
                    (first + k, x)
                };
                let p = &src[(sy * w + sx) * 3..(sy * w + sx) * 3 + 3];
                for c in 0..3 {
                    acc[c] += wgt * p[c] as f64;
                }
            }
            for c in 0..3 {
                dst[(y * ow + x) * 3 + c] = (acc[c] + 0.5).floor().clamp(0.0, 255.0) as u8;
            }
        }
    }
    dst
}

fn load_rgb(path: &Path) -> Result<(Vec<u8>, usize, usize), ImageInputError> {
    let err = |message: String| ImageInputError::Decode {
        path: path.to_path_buf(),
        message,
    };
    let img = image::ImageReader::open(path)
        .map_err(|e| err(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| err(e.to_string()))?
        .decode()
        .map_err(|e| err(e.to_string()))?;
    let rgba = img.to_rgba8();
    let (w, h) = (rgba.width() as usize, rgba.height() as usize);
    if w == 0 || h == 0 {
        return Err(err("the image is empty".into()));
    }
    let mut rgb = Vec::with_capacity(w * h * 3);
    for p in rgba.pixels() {
        let a = p[3] as f64 / 255.0;
        for c in 0..3 {
            // Alpha composite onto white, as the reference does for RGBA inputs.
            rgb.push((p[c] as f64 * a + 255.0 * (1.0 - a)).round() as u8);
        }
    }
    Ok((rgb, h, w))
}

/// Loads and preprocesses image files in VGGT's "crop" mode.
pub fn load_vggt_images(paths: &[PathBuf]) -> Result<PreparedImages, ImageInputError> {
    if paths.is_empty() {
        return Err(ImageInputError::Empty);
    }
    let mut frames = Vec::with_capacity(paths.len());
    for path in paths {
        let (rgb, h, w) = load_rgb(path)?;
        let new_w = VGGT_TARGET_SIZE;
        let new_h = (((h as f64 * (new_w as f64 / w as f64)) / 14.0).round() as usize * 14).max(14);
        let horizontal = resample_u8(&rgb, h, w, new_w, true);
        let resized = resample_u8(&horizontal, h, new_w, new_h, false);
        let (crop_top, out_h) = if new_h > VGGT_TARGET_SIZE {
            ((new_h - VGGT_TARGET_SIZE) / 2, VGGT_TARGET_SIZE)
        } else {
            (0, new_h)
        };
        let mut chw = vec![0.0f32; 3 * out_h * new_w];
        for y in 0..out_h {
            for x in 0..new_w {
                for c in 0..3 {
                    chw[(c * out_h + y) * new_w + x] =
                        resized[((y + crop_top) * new_w + x) * 3 + c] as f32 / 255.0;
                }
            }
        }
        frames.push((chw, out_h, new_w));
    }
    let height = frames.iter().map(|f| f.1).max().unwrap_or(0);
    let width = frames.iter().map(|f| f.2).max().unwrap_or(0);
    let mut data = Vec::with_capacity(frames.len() * 3 * height * width);
    for (chw, h, w) in &frames {
        let (top, left) = ((height - h) / 2, (width - w) / 2);
        for c in 0..3 {
            for y in 0..height {
                for x in 0..width {
                    let inside = y >= top && y < top + h && x >= left && x < left + w;
                    data.push(if inside {
                        chw[(c * h + (y - top)) * w + (x - left)]
                    } else {
                        1.0
                    });
                }
            }
        }
    }
    Ok(PreparedImages {
        data,
        frames: frames.len(),
        height,
        width,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_png(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) {
        let mut img = image::RgbImage::new(w, h);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb(f(x, y));
        }
        img.save(path).unwrap();
    }

    #[test]
    fn sizes_follow_the_crop_mode() {
        let dir = tempfile::tempdir().unwrap();
        let wide = dir.path().join("wide.png");
        let tall = dir.path().join("tall.png");
        write_png(&wide, 640, 480, |x, _| [(x % 256) as u8, 100, 200]);
        write_png(&tall, 300, 600, |_, y| [50, (y % 256) as u8, 10]);
        let one = load_vggt_images(std::slice::from_ref(&wide)).unwrap();
        // 480 · 518/640 = 388.5 → 27.75 patches → 28 → 392 rows.
        assert_eq!((one.frames, one.height, one.width), (1, 392, 518));
        let both = load_vggt_images(&[wide, tall]).unwrap();
        // The tall image is cropped to 518 rows; the wide one is padded with white to 518.
        assert_eq!((both.frames, both.height, both.width), (2, 518, 518));
        let first_row_wide = &both.data[0..518];
        assert!(first_row_wide.iter().all(|v| *v == 1.0), "padding is white");
        assert!(both.data.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn a_constant_image_stays_constant_and_bad_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let flat = dir.path().join("flat.png");
        write_png(&flat, 100, 100, |_, _| [51, 102, 153]);
        let out = load_vggt_images(&[flat]).unwrap();
        assert_eq!((out.height, out.width), (518, 518));
        let plane = out.height * out.width;
        for (c, want) in [51.0f32, 102.0, 153.0].iter().enumerate() {
            assert!(
                out.data[c * plane..(c + 1) * plane]
                    .iter()
                    .all(|v| (v * 255.0 - want).abs() < 0.51)
            );
        }
        let bogus = dir.path().join("bogus.png");
        std::fs::write(&bogus, b"not a png").unwrap();
        let err = load_vggt_images(&[bogus]).unwrap_err().to_string();
        assert!(err.contains("bogus.png"), "{err}");
        assert!(matches!(load_vggt_images(&[]), Err(ImageInputError::Empty)));
    }
}
