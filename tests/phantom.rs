//! Phantom anatomy checks on every training and test seed: the reference A4C slice shows the four
//! chambers in the ASE layout and no aorta; an anterior tilt brings the aorta in (five-chamber view).
use rayon::prelude::*;
use usview::anatomy::code;
use usview::sim::{SectorGeometry, Slicer};
use usview::volume::phantom::{generate_with_params, PhantomConfig};
use usview::volume::reference::{anterior_tilt_sign, reference_a4c, ReferenceConfig};

/// (pixel count, mean theta, mean r) of a code in a label slice.
fn stats(map: &[u8], g: &SectorGeometry, c: u8) -> (usize, f64, f64) {
    let (mut n, mut st, mut sr) = (0usize, 0.0, 0.0);
    for i in 0..g.height {
        for j in 0..g.width {
            if map[i * g.width + j] == c {
                let (r, t) = g.polar_of_pixel(i, j);
                n += 1;
                st += t;
                sr += r;
            }
        }
    }
    (n, st / n.max(1) as f64, sr / n.max(1) as f64)
}

#[test]
fn reference_a4c_layout_on_all_seeds() {
    let seeds: Vec<u64> = (1..=12).chain(101..=120).collect();
    let g = SectorGeometry::with_size(128, 128);
    let min_px = 40.0 * g.area_scale();
    let failures: Vec<String> = seeds
        .par_iter()
        .filter_map(|&seed| {
            let (vol, p) = generate_with_params(seed, &PhantomConfig::default());
            let r = match reference_a4c(&vol, &ReferenceConfig::default()) {
                Ok(r) => r,
                Err(e) => return Some(format!("seed {seed}: {e}")),
            };
            let s = Slicer::new(g);
            let map = s.slice(&vol, &r.pose);
            let [rv, lv, ra, la, ao] = [code::RV, code::LV, code::RA, code::LA, code::AO].map(|c| stats(&map, &g, c));
            let mut why = Vec::new();
            for (name, st) in [("RV", rv), ("LV", lv), ("RA", ra), ("LA", la)] {
                if (st.0 as f64) < min_px {
                    why.push(format!("{name} not visible ({} px)", st.0));
                }
            }
            if lv.1 <= rv.1 {
                why.push(format!("LV not right of RV (theta {:.3} vs {:.3})", lv.1, rv.1));
            }
            if la.2 <= lv.2 || ra.2 <= rv.2 {
                why.push(format!(
                    "atria not deeper (r LA {:.3} LV {:.3} RA {:.3} RV {:.3})",
                    la.2, lv.2, ra.2, rv.2
                ));
            }
            if ao.0 > 0 {
                why.push(format!("aorta visible in the reference plane ({} px)", ao.0));
            }
            let ratio = lv.0 as f64 / la.0.max(1) as f64;
            if !(1.3..=3.2).contains(&ratio) {
                why.push(format!("LV:LA area ratio {ratio:.2} outside 1.3..3.2"));
            }
            let sign = anterior_tilt_sign(&vol, &r.pose);
            // Five-chamber view: the aorta is in at 10 and 15 deg of anterior tilt (by 20 deg the
            // plane may pass above the aortic root on a short ascending aorta).
            let ao_px: Vec<usize> = [10.0f64, 15.0, 20.0]
                .iter()
                .map(|deg| {
                    stats(
                        &s.slice(&vol, &r.pose.rotated(0, sign * deg.to_radians())),
                        &g,
                        code::AO,
                    )
                    .0
                })
                .collect();
            if (ao_px[0] as f64) < min_px || (ao_px[1] as f64) < min_px {
                why.push(format!(
                    "anterior tilt does not bring the aorta in (AO px at 10/15/20 deg: {ao_px:?})"
                ));
            }
            if !(75.0..=100.0).contains(&(p.lv_length_mm + p.wall_mm)) {
                why.push(format!("LV long axis {:.1} mm", p.lv_length_mm + p.wall_mm));
            }
            (!why.is_empty()).then(|| format!("seed {seed}: {}", why.join("; ")))
        })
        .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
