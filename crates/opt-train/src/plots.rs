//! PNG plots of a run's curves, drawn from its `metrics.jsonl` at the end of training: one panel
//! per logged scalar (title, value range, step range), grouped into `plots/losses.png`,
//! `plots/optimizer.png`, `plots/validation.png` and `plots/stats.png`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

const PANEL_W: u32 = 320;
const PANEL_H: u32 = 190;
const COLUMNS: u32 = 4;
const MARGIN_L: i64 = 8;
const MARGIN_T: i64 = 22;
const MARGIN_B: i64 = 22;
const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
const INK: Rgb<u8> = Rgb([40, 40, 40]);
const GRID: Rgb<u8> = Rgb([220, 220, 220]);
const CURVE: Rgb<u8> = Rgb([31, 119, 180]);

/// Every scalar series of a metrics file: `eval/<metric>` for validation lines, the logged key
/// otherwise (`step` and `eta_s` excluded), each as (step, value) in file order.
pub fn read_series(metrics: &Path) -> std::io::Result<BTreeMap<String, Vec<(f64, f64)>>> {
    // Lossy: a torn or corrupted line (a kill mid-write, a bad disk) is skipped like any
    // line that does not parse, instead of failing the whole plot.
    let text = String::from_utf8_lossy(&std::fs::read(metrics)?).into_owned();
    let mut series: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for line in text.lines() {
        let Ok(value) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let Some(step) = value["step"].as_f64() else {
            continue;
        };
        for (tag, x) in crate::tensorboard::scalars_of_line(&value) {
            if x.is_finite() {
                series.entry(tag).or_default().push((step, x));
            }
        }
    }
    Ok(series)
}

/// A named series of (step, value).
type Series<'a> = (&'a String, &'a Vec<(f64, f64)>);

/// Which figure a series belongs to.
fn figure_of(tag: &str) -> &'static str {
    if tag.starts_with("eval/") {
        "validation"
    } else if tag.starts_with("loss_") || tag == "objective" {
        "losses"
    } else if tag.starts_with("lr_") || tag.starts_with("grad_norm") {
        "optimizer"
    } else {
        "stats"
    }
}

/// Draws the plots of `run_dir/metrics.jsonl` into `run_dir/plots/`; returns the files written.
pub fn write_plots(run_dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let series = read_series(&run_dir.join("metrics.jsonl"))?;
    let mut figures: BTreeMap<&str, Vec<Series>> = BTreeMap::new();
    for (tag, points) in &series {
        figures
            .entry(figure_of(tag))
            .or_default()
            .push((tag, points));
    }
    let dir = run_dir.join("plots");
    std::fs::create_dir_all(&dir)?;
    let mut written = Vec::new();
    for (name, panels) in figures {
        let rows = (panels.len() as u32).div_ceil(COLUMNS);
        let cols = COLUMNS.min(panels.len() as u32);
        let mut img = RgbImage::from_pixel(cols * PANEL_W, rows * PANEL_H, BACKGROUND);
        for (i, (tag, points)) in panels.iter().enumerate() {
            let (col, row) = (i as u32 % COLUMNS, i as u32 / COLUMNS);
            draw_panel(
                &mut img,
                (col * PANEL_W) as i64,
                (row * PANEL_H) as i64,
                tag,
                points,
            );
        }
        let path = dir.join(format!("{name}.png"));
        let tmp = dir.join(format!(".{name}.png.tmp"));
        img.save_with_format(&tmp, image::ImageFormat::Png)
            .map_err(std::io::Error::other)?;
        std::fs::rename(&tmp, &path)?;
        written.push(path);
    }
    Ok(written)
}

fn draw_panel(img: &mut RgbImage, x0: i64, y0: i64, tag: &str, points: &[(f64, f64)]) {
    let (left, top) = (x0 + MARGIN_L, y0 + MARGIN_T);
    let (right, bottom) = (x0 + PANEL_W as i64 - 8, y0 + PANEL_H as i64 - MARGIN_B);
    draw_text(img, left, y0 + 6, tag, INK);
    for k in 0..=4 {
        let y = top + (bottom - top) * k / 4;
        line(img, (left, y), (right, y), GRID);
    }
    line(img, (left, top), (left, bottom), INK);
    line(img, (left, bottom), (right, bottom), INK);
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in points {
        xmin = xmin.min(x);
        xmax = xmax.max(x);
        ymin = ymin.min(y);
        ymax = ymax.max(y);
    }
    if points.is_empty() {
        return;
    }
    if ymax - ymin < 1e-12 * ymax.abs().max(1.0) {
        ymin -= 0.5;
        ymax += 0.5;
    }
    if xmax <= xmin {
        xmax = xmin + 1.0;
    }
    let to_px = |(x, y): (f64, f64)| {
        let px = left + ((x - xmin) / (xmax - xmin) * (right - left) as f64).round() as i64;
        let py = bottom - ((y - ymin) / (ymax - ymin) * (bottom - top) as f64).round() as i64;
        (px, py)
    };
    let mut previous = None;
    for &p in points {
        let q = to_px(p);
        match previous {
            Some(prev) => line(img, prev, q, CURVE),
            None => dot(img, q, CURVE),
        }
        previous = Some(q);
    }
    if points.len() <= 20 {
        for &p in points {
            dot(img, to_px(p), CURVE);
        }
    }
    draw_text(img, left + 4, top + 2, &format_value(ymax), INK);
    draw_text(img, left + 4, bottom - 10, &format_value(ymin), INK);
    draw_text(img, left, bottom + 6, &format_value(xmin), INK);
    let last = format_value(xmax);
    draw_text(img, right - 8 * last.len() as i64, bottom + 6, &last, INK);
}

/// A short label: 4 significant digits, scientific outside [1e-3, 1e5).
fn format_value(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) {
        format!("{v:.2e}")
    } else if v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        let digits = (4 - a.log10().floor() as i32 - 1).clamp(0, 6) as usize;
        format!("{v:.digits$}")
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn dot(img: &mut RgbImage, (x, y): (i64, i64), c: Rgb<u8>) {
    for dy in -1..=1 {
        for dx in -1..=1 {
            put(img, x + dx, y + dy, c);
        }
    }
}

/// Bresenham's line from `a` to `b` (pixels outside the image are skipped).
pub fn line(img: &mut RgbImage, (mut x, mut y): (i64, i64), (x1, y1): (i64, i64), c: Rgb<u8>) {
    let (dx, dy) = ((x1 - x).abs(), -(y1 - y).abs());
    let (sx, sy) = (if x < x1 { 1 } else { -1 }, if y < y1 { 1 } else { -1 });
    let mut err = dx + dy;
    loop {
        put(img, x, y, c);
        if x == x1 && y == y1 {
            return;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// 8×8 bitmap text (public-domain font8x8 glyphs, ASCII) with its top-left corner at (x, y).
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, c: Rgb<u8>) {
    for (i, ch) in text.chars().enumerate() {
        let glyph = font8x8::legacy::BASIC_LEGACY
            .get(ch as usize)
            .copied()
            .unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    put(img, x + 8 * i as i64 + col, y + row as i64, c);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_every_series_into_its_figure() {
        let dir = tempfile::tempdir().unwrap();
        let lines = [
            r#"{"step":0,"eval":{"rot_deg":150.0,"10deg5cm":0.0},"objects":4}"#,
            r#"{"step":10,"objective":3.0,"loss_camera":1.0,"lr_heads":0.001,"eta_s":5.0}"#,
            r#"{"step":20,"objective":2.0,"loss_camera":0.5,"lr_heads":0.0005,"eta_s":2.0}"#,
            r#"{"step":20,"eval":{"rot_deg":40.0,"10deg5cm":25.0},"objects":4}"#,
        ];
        std::fs::write(dir.path().join("metrics.jsonl"), lines.join("\n")).unwrap();
        let series = read_series(&dir.path().join("metrics.jsonl")).unwrap();
        assert_eq!(series["objective"], [(10.0, 3.0), (20.0, 2.0)]);
        assert_eq!(series["eval/rot_deg"], [(0.0, 150.0), (20.0, 40.0)]);
        assert!(!series.contains_key("eta_s"));
        let files = write_plots(dir.path()).unwrap();
        let names: Vec<_> = files
            .iter()
            .map(|p| p.file_name().unwrap().to_str().unwrap().to_string())
            .collect();
        assert_eq!(
            names,
            ["losses.png", "optimizer.png", "stats.png", "validation.png"]
        );
        let losses = image::open(&files[0]).unwrap().to_rgb8();
        assert_eq!(losses.dimensions(), (2 * PANEL_W, PANEL_H));
        let curve = losses.pixels().filter(|p| **p == CURVE).count();
        assert!(curve > 50, "the curves are drawn ({curve} pixels)");
        let ink = losses.pixels().filter(|p| **p == INK).count();
        assert!(ink > 200, "titles and axes are drawn ({ink} pixels)");
    }

    #[test]
    fn labels_are_short() {
        assert_eq!(format_value(1000.0), "1000");
        assert_eq!(format_value(0.5), "0.5000");
        assert_eq!(format_value(42.71), "42.71");
        assert_eq!(format_value(5e-4), "5.00e-4");
    }
}
