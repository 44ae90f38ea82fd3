//! Renders reference A4C views of procedural phantoms and one special-case example per artifact,
//! each B-mode image beside its colour label map, into `docs/images/` (or the folder given).
//!
//! `cargo run --release --example render_gallery -- [OUT_DIR] [SEEDS]` (SEEDS like `1,2,3`);
//! `GALLERY_SCALE=2` enlarges the PNGs (nearest neighbour) for inspection.

use anyhow::{Context, Result};
use usview::anatomy::code;
use usview::sim::render::{Artifacts, DropoutSide, RenderConfig, Renderer};
use usview::sim::{ProbePose, SectorGeometry, Slicer};
use usview::volume::phantom::{generate, PhantomConfig};
use usview::volume::reference::{reference_a4c, ReferenceConfig};
use usview::volume::LabelVolume;

/// RGB of a label code for the label-map panel.
fn colour(c: u8) -> [u8; 3] {
    match c {
        code::RV => [60, 110, 255],
        code::LV => [230, 40, 40],
        code::RA => [40, 210, 230],
        code::LA => [255, 150, 30],
        code::MV => [255, 255, 0],
        code::TV => [40, 255, 80],
        code::AO => [230, 60, 230],
        code::MYO => [150, 80, 60],
        code::PA => [140, 70, 200],
        code::CARDIAC_WALL => [170, 120, 110],
        code::PERICARDIUM => [235, 225, 200],
        code::CHEST_WALL => [120, 100, 70],
        code::LUNG => [150, 190, 230],
        code::SOFT_TISSUE => [70, 70, 70],
        code::RIB => [255, 255, 255],
        _ => [30, 30, 30],
    }
}

/// B-mode | label map, side by side.
fn save_pair(path: &std::path::Path, g: &SectorGeometry, bmode: &[u8], labels: &[u8], mask: &[u8]) -> Result<()> {
    let (h, w) = (g.height as u32, g.width as u32);
    let mut img = image::RgbImage::new(2 * w + 4, h);
    for i in 0..h {
        for j in 0..w {
            let k = (i * w + j) as usize;
            let v = bmode[k];
            img.put_pixel(j, i, image::Rgb([v, v, v]));
            let c = if mask[k] == 1 { colour(labels[k]) } else { [0, 0, 0] };
            img.put_pixel(w + 4 + j, i, image::Rgb(c));
        }
    }
    let scale: u32 = std::env::var("GALLERY_SCALE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    if scale > 1 {
        img = image::imageops::resize(
            &img,
            img.width() * scale,
            img.height() * scale,
            image::imageops::FilterType::Nearest,
        );
    }
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

/// `code:mean` of the image over each label's pixels inside the sector.
fn grey_by_label(bmode: &[u8], labels: &[u8], mask: &[u8]) -> String {
    let mut sum = [0u64; 256];
    let mut n = [0u64; 256];
    for ((&v, &c), &m) in bmode.iter().zip(labels).zip(mask) {
        if m == 1 {
            sum[c as usize] += v as u64;
            n[c as usize] += 1;
        }
    }
    (0..256)
        .filter(|&c| n[c] > 50)
        .map(|c| format!("{c}:{:.0}", sum[c] as f64 / n[c] as f64))
        .collect::<Vec<_>>()
        .join(" ")
}

struct Case {
    name: &'static str,
    set: fn(&mut RenderConfig),
}

fn clean(c: &mut RenderConfig) {
    let a = &mut c.artifacts;
    a.lung_shadow.odds.probability = 0.0;
    a.low_contrast.odds.probability = 0.0;
    a.dropout.odds.probability = 0.0;
    a.clutter.odds.probability = 0.0;
    a.gain.odds.probability = 0.0;
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = std::path::PathBuf::from(args.get(1).map(String::as_str).unwrap_or("docs/images"));
    let seeds = usview::util::parse_seeds(args.get(2).map(String::as_str).unwrap_or("1,2,3"))?;
    std::fs::create_dir_all(&out)?;
    let g = SectorGeometry::default();
    let mask = g.sector_mask();
    let slicer = Slicer::new(g);
    let mut labels = vec![0u8; g.height * g.width];
    let mut bmode = vec![0u8; g.height * g.width];
    let mut vols: Vec<(u64, LabelVolume, ProbePose)> = Vec::new();
    for &seed in &seeds {
        let vol = generate(seed, &PhantomConfig::default());
        let reference = reference_a4c(&vol, &ReferenceConfig::default())?;
        vols.push((seed, vol, reference.pose));
    }
    let base = RenderConfig::load(std::path::Path::new("configs/sim.toml"))?;
    let mut cfg = base.clone();
    clean(&mut cfg);
    let mut r = Renderer::new(g, cfg)?;
    for (seed, vol, pose) in &vols {
        slicer.slice_into(vol, pose, &mut labels);
        r.render(vol, pose, *seed, &mut bmode);
        let path = out.join(format!("a4c_seed{seed}.png"));
        save_pair(&path, &g, &bmode, &labels, &mask)?;
        println!(
            "{} mean grey per label: {}",
            path.display(),
            grey_by_label(&bmode, &labels, &mask)
        );
    }
    let cases = [
        Case {
            name: "lung_shadow",
            set: |c| {
                c.artifacts.lung_shadow.odds.probability = 1.0;
                c.artifacts.lung_shadow.odds.strength = [0.9, 0.9];
            },
        },
        Case {
            name: "low_contrast",
            set: |c| {
                c.artifacts.low_contrast.odds.probability = 1.0;
                c.artifacts.low_contrast.odds.strength = [0.9, 0.9];
            },
        },
        Case {
            name: "dropout",
            set: |c| {
                c.artifacts.dropout.odds.probability = 1.0;
                c.artifacts.dropout.odds.strength = [0.9, 0.9];
                c.artifacts.dropout.side = DropoutSide::Right;
            },
        },
        Case {
            name: "clutter",
            set: |c| {
                c.artifacts.clutter.odds.probability = 1.0;
                c.artifacts.clutter.odds.strength = [0.9, 0.9];
            },
        },
        Case {
            name: "gain",
            set: |c| {
                c.artifacts.gain.odds.probability = 1.0;
                c.artifacts.gain.odds.strength = [0.9, 0.9];
            },
        },
    ];
    let (seed, vol, pose) = &vols[0];
    slicer.slice_into(vol, pose, &mut labels);
    for case in &cases {
        let mut cfg = base.clone();
        clean(&mut cfg);
        (case.set)(&mut cfg);
        let mut r = Renderer::new(g, cfg)?;
        let art: Artifacts = r.render_with_artifacts(vol, pose, *seed, &mut bmode);
        let path = out.join(format!("special_{}_seed{seed}.png", case.name));
        save_pair(&path, &g, &bmode, &labels, &mask)?;
        println!("{} {}", path.display(), serde_json::to_string(&art)?);
    }
    // The special-case preset as the benchmark set uses it: artifacts drawn from the render seed.
    let mut r = Renderer::new(g, base.clone().with_special_case(true))?;
    for k in 0..3u64 {
        let art = r.render_with_artifacts(vol, pose, 1000 + k, &mut bmode);
        let path = out.join(format!("special_preset_seed{seed}_r{k}.png"));
        save_pair(&path, &g, &bmode, &labels, &mask)?;
        println!("{} {}", path.display(), art.tags().join(","));
    }
    Ok(())
}
