//! Image reading shared by the loaders, with the channel conventions of the reference readers
//! (OpenCV: `cv2.imread` gives BGR; `[:, :, 2]` is the file's red channel).

use std::path::Path;

use image::{DynamicImage, ImageReader};

use super::error::DataError;

fn open(path: &Path) -> Result<DynamicImage, DataError> {
    if !path.is_file() {
        return Err(DataError::Io {
            path: path.to_path_buf(),
            message: "no such file".into(),
        });
    }
    ImageReader::open(path)
        .map_err(|e| DataError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?
        .with_guessed_format()
        .map_err(|e| DataError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?
        .decode()
        .map_err(|e| DataError::Image {
            path: path.to_path_buf(),
            message: format!("cannot decode: {e}"),
        })
}

/// An 8-bit RGB image: (width, height, row-major RGB).
pub fn read_rgb8(path: &Path) -> Result<(usize, usize, Vec<u8>), DataError> {
    let img = open(path)?.to_rgb8();
    Ok((img.width() as usize, img.height() as usize, img.into_raw()))
}

/// A single 8-bit channel as the reference reads masks: grey images as they are, colour images
/// their red channel (`cv2.imread(p)[:, :, 2]`).
pub fn read_mask8(path: &Path) -> Result<(usize, usize, Vec<u8>), DataError> {
    let img = open(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let data = match img {
        DynamicImage::ImageLuma8(g) => g.into_raw(),
        DynamicImage::ImageLumaA8(g) => g.pixels().map(|p| p.0[0]).collect(),
        other => other.to_rgb8().pixels().map(|p| p.0[0]).collect(),
    };
    Ok((w, h, data))
}

/// A 16-bit grey image (depth in file units).
pub fn read_gray16(path: &Path) -> Result<(usize, usize, Vec<u16>), DataError> {
    let img = open(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    match img {
        DynamicImage::ImageLuma16(g) => Ok((w, h, g.into_raw())),
        other => Err(DataError::Image {
            path: path.to_path_buf(),
            message: format!(
                "expected a 16-bit single-channel depth image, found {:?}",
                other.color()
            ),
        }),
    }
}

/// A `*_coord.png`'s RGB pixels as NOCS coordinates (`x = R/255 − ½`, `y = G/255 − ½`,
/// `z = ½ − B/255`, the NOCS and Omni6DPose convention); `[0, 0, 0]` where `instances` is 0
/// (background).
pub fn decode_coord(rgb: &[u8], instances: &[u32]) -> Vec<[f32; 3]> {
    rgb.chunks(3)
        .zip(instances)
        .map(|(p, instance)| {
            if *instance == 0 {
                [0.0; 3]
            } else {
                [
                    p[0] as f32 / 255.0 - 0.5,
                    p[1] as f32 / 255.0 - 0.5,
                    0.5 - p[2] as f32 / 255.0,
                ]
            }
        })
        .collect()
}
