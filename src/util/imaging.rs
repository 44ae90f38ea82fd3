//! Small imaging helpers: label colours, side-by-side panels, PNG output.
use crate::anatomy::code;
use anyhow::{Context, Result};
use image::RgbImage;
use std::path::Path;

/// Display colour of a compact label code (entities first, then tissue).
pub(crate) fn label_rgb(c: u8) -> [u8; 3] {
    match c {
        code::RV => [66, 135, 245],
        code::LV => [230, 57, 70],
        code::RA => [72, 201, 176],
        code::LA => [244, 162, 97],
        code::MV => [255, 255, 255],
        code::TV => [255, 230, 0],
        code::AO => [155, 89, 182],
        code::MYO => [120, 40, 40],
        code::PA => [90, 60, 160],
        code::CARDIAC_WALL => [110, 70, 60],
        code::PERICARDIUM => [200, 190, 150],
        code::CHEST_WALL => [90, 80, 70],
        code::LUNG => [40, 40, 60],
        code::SOFT_TISSUE => [55, 50, 45],
        code::RIB => [230, 230, 230],
        _ => [0, 0, 0],
    }
}

/// Colour image of a row-major class / label map.
pub fn colorize(map: &[u8], height: usize, width: usize) -> RgbImage {
    RgbImage::from_fn(width as u32, height as u32, |x, y| {
        image::Rgb(label_rgb(map[y as usize * width + x as usize]))
    })
}

/// Paste panels left to right with a 4 px black gutter.
pub fn hstack(panels: &[RgbImage]) -> RgbImage {
    let h = panels.iter().map(|p| p.height()).max().unwrap_or(0);
    let w: u32 = panels.iter().map(|p| p.width()).sum::<u32>() + 4 * panels.len().saturating_sub(1) as u32;
    let mut out = RgbImage::new(w, h);
    let mut x0 = 0;
    for p in panels {
        image::imageops::replace(&mut out, p, x0 as i64, 0);
        x0 += p.width() + 4;
    }
    out
}

/// A mono8 frame with a class map (0 background, `1 + class id`) blended in: 40 % fill in the
/// class colour ([`crate::anatomy::class_rgb`], as the Foxglove annotations), opaque boundaries.
pub fn overlay_class_map(gray: &[u8], map: &[u8], width: usize, height: usize) -> RgbImage {
    let rgb = |c: u8| {
        let [r, g, b] = crate::anatomy::class_rgb(c as usize - 1);
        [(r * 255.0) as f32, (g * 255.0) as f32, (b * 255.0) as f32]
    };
    RgbImage::from_fn(width as u32, height as u32, |x, y| {
        let (x, y) = (x as usize, y as usize);
        let v = gray[y * width + x];
        let c = map[y * width + x];
        if c == 0 {
            return image::Rgb([v, v, v]);
        }
        let edge = [(0i64, 1i64), (1, 0), (0, -1), (-1, 0)].iter().any(|(dy, dx)| {
            let (yy, xx) = (y as i64 + dy, x as i64 + dx);
            yy < 0 || xx < 0 || yy >= height as i64 || xx >= width as i64 || map[yy as usize * width + xx as usize] != c
        });
        let a = if edge { 1.0 } else { 0.4 };
        let k = rgb(c);
        image::Rgb(std::array::from_fn(|i| ((1.0 - a) * v as f32 + a * k[i]).round() as u8))
    })
}

/// Save a PNG atomically.
pub fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .context("encoding PNG")?;
    super::write_atomic(path, &bytes)
}
