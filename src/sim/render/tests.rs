//! Renderer tests on a hand-made volume: an LV blood pool in a myocardial shell and an RV with a
//! thin wall, inside unlabelled (code 0) tissue under a chest-wall layer.

use super::config::SHIPPED_SIM_TOML;
use super::*;
use crate::sim::Slicer;
use crate::volume::axis_aligned_affine;
use nalgebra::{Point3, Vector3};

fn ellipsoid(p: [f64; 3], c: [f64; 3], r: [f64; 3]) -> f64 {
    ((p[0] - c[0]) / r[0]).powi(2) + ((p[1] - c[1]) / r[1]).powi(2) + ((p[2] - c[2]) / r[2]).powi(2)
}

/// 1 mm voxels; the probe at the world origin looks down +z.
fn heart_volume() -> LabelVolume {
    let dims = [120, 60, 170];
    let origin = [-60.0, -30.0, -5.0];
    let mut data = vec![0u8; dims[0] * dims[1] * dims[2]];
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let p = [origin[0] + i as f64, origin[1] + j as f64, origin[2] + k as f64];
                let lv = ellipsoid(p, [15.0, 0.0, 85.0], [16.0, 16.0, 38.0]);
                let lv_wall = ellipsoid(p, [15.0, 0.0, 85.0], [26.0, 26.0, 48.0]);
                let rv = ellipsoid(p, [-25.0, 0.0, 85.0], [13.0, 16.0, 32.0]);
                let rv_wall = ellipsoid(p, [-25.0, 0.0, 85.0], [16.0, 19.0, 35.0]);
                let c = if rv < 1.0 {
                    code::RV
                } else if lv < 1.0 {
                    code::LV
                } else if lv_wall < 1.0 {
                    code::MYO
                } else if rv_wall < 1.0 {
                    code::CARDIAC_WALL
                } else if p[2] < 12.0 {
                    code::CHEST_WALL
                } else {
                    code::BACKGROUND
                };
                data[i + dims[0] * (j + dims[1] * k)] = c;
            }
        }
    }
    LabelVolume::new(dims, data, axis_aligned_affine([1.0; 3], origin)).expect("valid test volume")
}

fn pose_at(x_mm: f64) -> ProbePose {
    ProbePose::from_axes(Point3::new(x_mm, 0.0, 0.0), Vector3::x(), Vector3::z())
}

/// All artifacts off.
fn clean_config() -> RenderConfig {
    let mut c = RenderConfig::default();
    let a = &mut c.artifacts;
    a.lung_shadow.odds.probability = 0.0;
    a.low_contrast.odds.probability = 0.0;
    a.dropout.odds.probability = 0.0;
    a.clutter.odds.probability = 0.0;
    a.gain.odds.probability = 0.0;
    c
}

fn render(cfg: RenderConfig, seed: u64) -> (Vec<u8>, Artifacts) {
    let g = SectorGeometry::default();
    let mut r = Renderer::new(g, cfg).expect("valid config");
    let mut out = vec![0u8; g.height * g.width];
    let art = r.render_with_artifacts(&heart_volume(), &pose_at(0.0), seed, &mut out);
    (out, art)
}

/// Mean image value over the pixels selected by `keep(row, col)`.
fn mean_where(img: &[u8], w: usize, keep: impl Fn(usize, usize) -> bool) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for (i, &v) in img.iter().enumerate() {
        if keep(i / w, i % w) {
            s += v as f64;
            n += 1;
        }
    }
    assert!(n > 0, "empty selection");
    s / n as f64
}

fn correlation(a: &[u8], b: &[u8]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (
        a.iter().map(|&v| v as f64).sum::<f64>() / n,
        b.iter().map(|&v| v as f64).sum::<f64>() / n,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (x as f64 - ma, y as f64 - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    sab / (saa * sbb).sqrt()
}

#[test]
fn deterministic_and_seed_selects_realisation() {
    let (a, art_a) = render(RenderConfig::default(), 11);
    let (b, art_b) = render(RenderConfig::default(), 11);
    assert_eq!(a, b, "same inputs and seed give the same bytes");
    assert_eq!(art_a, art_b);
    // Re-rendering with the same renderer (dirty buffers) gives the same bytes too.
    let g = SectorGeometry::default();
    let mut r = Renderer::new(g, RenderConfig::default()).expect("valid config");
    let vol = heart_volume();
    let mut c = vec![0u8; g.height * g.width];
    r.render(&vol, &pose_at(3.0), 99, &mut c);
    r.render(&vol, &pose_at(0.0), 11, &mut c);
    assert_eq!(a, c);
    let (d, _) = render(RenderConfig::default(), 12);
    assert_ne!(a, d);
}

#[test]
fn any_thread_count_gives_the_same_bytes() {
    let g = SectorGeometry::default();
    let vol = heart_volume();
    for cfg in [RenderConfig::default(), RenderConfig::special_case()] {
        let mut one = Renderer::new(g, cfg.clone()).expect("valid config");
        let mut want = vec![0u8; g.height * g.width];
        let art = one.render_with_artifacts(&vol, &pose_at(1.5), 21, &mut want);
        for threads in [2, 3] {
            let mut r = Renderer::new(g, cfg.clone()).expect("valid config");
            r.set_threads(threads);
            let mut got = vec![0u8; g.height * g.width];
            // twice: the second frame runs on buffers the first left behind
            r.render(&vol, &pose_at(-2.0), 5, &mut got);
            assert_eq!(r.render_with_artifacts(&vol, &pose_at(1.5), 21, &mut got), art);
            assert!(got == want, "{threads} threads");
        }
    }
}

#[test]
fn sector_mask_is_respected() {
    let g = SectorGeometry::default();
    let (img, _) = render(RenderConfig::default(), 1);
    let mask = g.sector_mask();
    let mut inside_nonzero = 0;
    for (i, (&v, &m)) in img.iter().zip(&mask).enumerate() {
        if m == 0 {
            assert_eq!(v, 0, "pixel {i} outside the sector");
        } else if v > 0 {
            inside_nonzero += 1;
        }
    }
    let inside = mask.iter().filter(|&&m| m == 1).count();
    assert!(
        inside_nonzero * 10 > inside * 9,
        "{inside_nonzero} of {inside} inside pixels are lit"
    );
    // Another image size and sector shape.
    let g = SectorGeometry {
        height: 96,
        width: 128,
        depth_mm: 120.0,
        half_angle_deg: 30.0,
    };
    let mut r = Renderer::new(g, RenderConfig::default()).expect("valid config");
    let mut img = vec![7u8; 96 * 128];
    r.render(&heart_volume(), &pose_at(0.0), 2, &mut img);
    for (i, (&v, &m)) in img.iter().zip(&g.sector_mask()).enumerate() {
        assert!(
            m == 1 || v == 0,
            "pixel {i} outside the {}x{} sector",
            g.height,
            g.width
        );
    }
    assert!(img.iter().filter(|&&v| v > 0).count() > 96 * 128 / 3);
}

#[test]
fn blood_is_darker_than_myocardium_but_not_black() {
    let g = SectorGeometry::default();
    let (img, _) = render(clean_config(), 3);
    let labels = Slicer::new(g).slice(&heart_volume(), &pose_at(0.0));
    let mean_of = |c: u8| mean_where(&img, g.width, |i, j| labels[i * g.width + j] == c);
    let (lv, rv, myo) = (mean_of(code::LV), mean_of(code::RV), mean_of(code::MYO));
    assert!(myo > lv + 60.0, "myocardium {myo:.1} vs LV blood {lv:.1}");
    assert!(myo > rv + 60.0, "myocardium {myo:.1} vs RV blood {rv:.1}");
    assert!(lv > 3.0, "blood is dark but not black: {lv:.1}");
}

#[test]
fn speckle_is_fixed_to_the_anatomy() {
    let g = SectorGeometry::default();
    let vol = heart_volume();
    let mut r = Renderer::new(g, clean_config()).expect("valid config");
    let mut a = vec![0u8; g.height * g.width];
    let mut b = a.clone();
    let mut c = a.clone();
    r.render(&vol, &pose_at(0.0), 5, &mut a);
    r.render(&vol, &pose_at(0.1), 5, &mut b);
    r.render(&vol, &pose_at(0.0), 6, &mut c);
    // Only the speckle differs between seeds; a 0.1 mm shift keeps most of it.
    let (moved, reseeded) = (correlation(&a, &b), correlation(&a, &c));
    assert!(
        (1.0 - moved) * 4.0 < 1.0 - reseeded,
        "shifted {moved:.4} vs other seed {reseeded:.4}"
    );
}

/// Render clean and with one artifact forced at full strength.
fn with_and_without(set: impl Fn(&mut RenderConfig)) -> (Vec<u8>, Vec<u8>, Artifacts) {
    let mut cfg = clean_config();
    set(&mut cfg);
    let (on, art) = render(cfg, 4);
    let (off, none) = render(clean_config(), 4);
    assert!(!none.any());
    (on, off, art)
}

#[test]
fn lung_shadow_darkens_the_left() {
    let (on, off, art) = with_and_without(|c| {
        let l = &mut c.artifacts.lung_shadow;
        l.odds.probability = 1.0;
        l.odds.strength = [1.0, 1.0];
        l.pleura_depth_mm = [20.0, 20.0];
    });
    assert_eq!(art.tags(), vec!["lung_shadow"]);
    let (w, mask) = (256, SectorGeometry::default().sector_mask());
    let deep_left = |i: usize, j: usize| i > 110 && j < 80 && mask[i * w + j] == 1;
    let deep_right = |i: usize, j: usize| i > 110 && j > 176 && mask[i * w + j] == 1;
    let (l_on, l_off) = (mean_where(&on, w, deep_left), mean_where(&off, w, deep_left));
    let (r_on, r_off) = (mean_where(&on, w, deep_right), mean_where(&off, w, deep_right));
    assert!(
        l_off > 40.0 && l_on < 0.25 * l_off,
        "left: {l_on:.1} with shadow vs {l_off:.1}"
    );
    assert!((r_on - r_off).abs() < 3.0, "right: {r_on:.1} vs {r_off:.1}");
}

#[test]
fn dropout_darkens_the_chosen_edge() {
    let (on, off, art) = with_and_without(|c| {
        let d = &mut c.artifacts.dropout;
        d.odds.probability = 1.0;
        d.odds.strength = [1.0, 1.0];
        d.side = DropoutSide::Right;
    });
    assert_eq!(art.dropout_side, DropoutSide::Right);
    let g = SectorGeometry::default();
    let spans = g.row_spans();
    // the outermost pixels of each deep row
    let right_edge = |i: usize, j: usize| i > 60 && spans[i].1 > 0 && j + 6 >= spans[i].1 && j < spans[i].1;
    let left_edge = |i: usize, j: usize| i > 60 && spans[i].1 > 0 && j >= spans[i].0 && j < spans[i].0 + 6;
    let (r_on, r_off) = (mean_where(&on, 256, right_edge), mean_where(&off, 256, right_edge));
    let (l_on, l_off) = (mean_where(&on, 256, left_edge), mean_where(&off, 256, left_edge));
    assert!(r_on + 30.0 < r_off, "right edge: {r_on:.1} vs {r_off:.1}");
    assert!((l_on - l_off).abs() < 2.0, "left edge: {l_on:.1} vs {l_off:.1}");
}

#[test]
fn clutter_hazes_the_near_field() {
    let mut cfg = clean_config();
    let k = &mut cfg.artifacts.clutter;
    k.odds.probability = 1.0;
    k.odds.strength = [1.0, 1.0];
    // Probe 25 mm deeper: the LV apex cavity lies in the first centimetres.
    let g = SectorGeometry::default();
    let vol = heart_volume();
    let pose = ProbePose::from_axes(Point3::new(0.0, 0.0, 25.0), Vector3::x(), Vector3::z());
    let labels = Slicer::new(g).slice(&vol, &pose);
    let (mut on, mut off) = (vec![0u8; 256 * 256], vec![0u8; 256 * 256]);
    let art = Renderer::new(g, cfg)
        .expect("valid")
        .render_with_artifacts(&vol, &pose, 4, &mut on);
    Renderer::new(g, clean_config())
        .expect("valid")
        .render(&vol, &pose, 4, &mut off);
    assert!(art.clutter > 0.0);
    let near_blood = |i: usize, j: usize| i < 64 && labels[i * 256 + j] == code::LV; // < 40 mm
    let deep = |i: usize, _: usize| i > 200;
    let (n_on, n_off) = (mean_where(&on, 256, near_blood), mean_where(&off, 256, near_blood));
    assert!(
        n_on > n_off + 25.0,
        "near-field blood {n_on:.1} with clutter vs {n_off:.1}"
    );
    assert!((mean_where(&on, 256, deep) - mean_where(&off, 256, deep)).abs() < 2.0);
}

#[test]
fn gain_and_low_contrast_change_levels() {
    let (on, off, art) = with_and_without(|c| {
        let g = &mut c.artifacts.gain;
        g.odds.probability = 1.0;
        g.odds.strength = [1.0, 1.0];
    });
    let all = |_: usize, _: usize| true;
    let delta = mean_where(&on, 256, all) - mean_where(&off, 256, all);
    assert!(
        art.gain_db.abs() > 11.0 && delta * art.gain_db as f64 > 0.0,
        "gain {} dB moved the mean by {delta:.1}",
        art.gain_db
    );

    let (on, off, art) = with_and_without(|c| {
        let l = &mut c.artifacts.low_contrast;
        l.odds.probability = 1.0;
        l.odds.strength = [1.0, 1.0];
    });
    assert!(art.low_contrast > 0.0);
    let labels = Slicer::new(SectorGeometry::default()).slice(&heart_volume(), &pose_at(0.0));
    let lv = |i: usize, j: usize| labels[i * 256 + j] == code::LV;
    let myo = |i: usize, j: usize| labels[i * 256 + j] == code::MYO;
    let contrast = |img: &[u8]| mean_where(img, 256, myo) - mean_where(img, 256, lv);
    assert!(
        contrast(&on) + 40.0 < contrast(&off),
        "contrast {:.1} vs {:.1}",
        contrast(&on),
        contrast(&off)
    );
}

#[test]
fn special_case_applies_an_artifact_to_every_frame() {
    for seed in 0..20 {
        let a = artifacts::draw(&RenderConfig::special_case().artifacts, true, seed, 40.0);
        assert!(a.any(), "seed {seed}");
    }
    let n_plain = (0..200)
        .filter(|&s| artifacts::draw(&RenderConfig::default().artifacts, false, s, 40.0).any())
        .count();
    assert!(n_plain < 120, "{n_plain} of 200 plain frames have artifacts");
}

#[test]
fn shipped_config_is_the_default() {
    let parsed = RenderConfig::from_toml_str(SHIPPED_SIM_TOML).expect("shipped sim.toml parses");
    assert_eq!(parsed, RenderConfig::default());
    assert!(RenderConfig::default().validate().is_ok());
    // a partial table fills in defaults
    let partial = RenderConfig::from_toml_str("[render]\ngain_db = 3.0\n").expect("partial config");
    assert_eq!(partial.gain_db, 3.0);
    assert_eq!(partial.tissue, TissueTable::default());
    // the flattened odds keys: a partial artifact table keeps that artifact's own defaults
    let lung = RenderConfig::from_toml_str("[render.artifacts.lung_shadow]\nstrength = [0.5, 0.9]\n")
        .expect("partial artifact table");
    let want = ArtifactOdds {
        strength: [0.5, 0.9],
        ..RenderConfig::default().artifacts.lung_shadow.odds
    };
    assert_eq!(lung.artifacts.lung_shadow.odds, want);
    assert_eq!(lung.artifacts.lung_shadow.odds.probability, 0.05);
    assert_eq!(lung.artifacts.dropout, RenderConfig::default().artifacts.dropout);
    let e = RenderConfig::from_toml_str("[render.artifacts.gain]\nprobabilty = 0.2\n")
        .expect_err("misspelt odds key")
        .to_string();
    assert!(e.contains("probabilty") && !e.contains('\n'), "{e}");
}

#[test]
fn config_rejects_bad_values() {
    let bad = |f: &dyn Fn(&mut RenderConfig)| {
        let mut c = RenderConfig::default();
        f(&mut c);
        let e = c.validate().expect_err("must be rejected").to_string();
        assert!(!e.contains('\n'), "one line: {e}");
        e
    };
    assert!(bad(&|c| c.artifacts.lung_shadow.odds.probability = -0.1).contains("lung_shadow.probability"));
    assert!(bad(&|c| c.artifacts.gain.odds.strength = [0.8, 0.2]).contains("gain.strength"));
    assert!(bad(&|c| c.beams = 2).contains("beams"));
    assert!(bad(&|c| c.dynamic_range_db = f64::NAN).contains("dynamic_range_db"));
    assert!(bad(&|c| c.tissue.blood.impedance_mrayl = 0.0).contains("blood.impedance_mrayl"));
    assert!(bad(&|c| c.tissue.rib.atten_db_cm_mhz = -1.0).contains("rib.atten"));
    let e = RenderConfig::from_toml_str("[render]\nbeems = 3\n").expect_err("unknown key");
    let e = e.to_string();
    assert!(e.contains("beems") && !e.contains('\n'), "{e}");
    assert!(RenderConfig::from_toml_str("[render.artifacts.clutter]\nprobability = 2.0\n").is_err());
    assert!(
        RenderConfig::from_toml_str("[other]\nx = 1\n").is_err(),
        "no [render] table"
    );
    assert!(Renderer::new(
        SectorGeometry {
            depth_mm: -1.0,
            ..Default::default()
        },
        RenderConfig::default()
    )
    .is_err());
}
