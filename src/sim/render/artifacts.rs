//! The "Special Case" artifacts actually applied to one frame, drawn from the seed alone (not the
//! pose), so a sequence of frames rendered with one seed keeps the same difficulties.

use super::config::{ArtifactsConfig, DropoutSide};
use super::noise::SplitMix64;
use serde::{Deserialize, Serialize};

/// Artifacts applied to one frame: strengths in [0, 1] (0 = not applied) plus the drawn geometry.
/// Serialises into dataset metadata; [`Artifacts::tags`] gives the special-case set tags.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Artifacts {
    /// Lung shadow strength (0 = off).
    pub lung_shadow: f32,
    /// Width of the lung wedge measured from the left sector edge (deg; 0 when off).
    pub lung_angle_deg: f32,
    /// Pleura depth at the left sector edge (mm; 0 when off).
    pub lung_pleura_depth_mm: f32,
    /// Low-contrast strength (0 = off).
    pub low_contrast: f32,
    /// Lateral dropout strength (0 = off).
    pub dropout: f32,
    /// Which edge(s) lost signal (`none` when off).
    pub dropout_side: DropoutSide,
    /// Near-field clutter strength (0 = off).
    pub clutter: f32,
    /// Gain change applied on top of the configured gain (dB; 0 = off).
    pub gain_db: f32,
}

/// Names of the special-case tags, in the order of [`Artifacts::tags`].
pub const ARTIFACT_TAGS: [&str; 5] = ["lung_shadow", "low_contrast", "dropout", "clutter", "gain"];

impl Artifacts {
    /// Tags of the applied artifacts (subset of [`ARTIFACT_TAGS`], in that order).
    pub fn tags(&self) -> Vec<&'static str> {
        let on = [
            self.lung_shadow > 0.0,
            self.low_contrast > 0.0,
            self.dropout > 0.0,
            self.clutter > 0.0,
            self.gain_db != 0.0,
        ];
        ARTIFACT_TAGS.iter().zip(on).filter(|(_, o)| *o).map(|(t, _)| *t).collect()
    }
    /// True when at least one artifact was applied.
    pub fn any(&self) -> bool {
        !self.tags().is_empty()
    }
}

/// One artifact's draw: `(strength, u1, u2)` with strength 0 when not drawn; `u1`, `u2` are spare
/// uniforms for its geometry. Always consumes the same number of values so the artifacts are
/// independent of each other's probabilities.
fn draw_one(rng: &mut SplitMix64, p: f64, range: [f64; 2], forced: bool) -> (f32, f64, f64) {
    let (u, v, a, b) = (rng.next_f64(), rng.next_f64(), rng.next_f64(), rng.next_f64());
    let s = range[0] + (range[1] - range[0]) * v;
    // A drawn strength of exactly 0 would read as "off": keep it visible.
    let s = if u < p || forced { s.max(1e-3) } else { 0.0 };
    (s as f32, a, b)
}

/// Draw the frame's artifacts from `seed`. With `special`, the special probabilities and strength
/// ranges are used and, when nothing was drawn, one artifact (chosen from the seed) is forced.
pub fn draw(cfg: &ArtifactsConfig, special: bool, seed: u64, half_angle_deg: f64) -> Artifacts {
    let mut rng = SplitMix64::new(seed ^ 0x5EC1_A1CA_5E00_0001);
    let forced = if special { Some(rng.next_u64() % 5) } else { None };
    let pick = |p: f64, sp: f64, s: [f64; 2], ss: [f64; 2]| if special { (sp, ss) } else { (p, s) };
    let mut any = false;
    let mut out = Artifacts::default();
    for pass in 0..2 {
        // Pass 0 draws with the probabilities; pass 1 (special only, nothing drawn) forces one.
        let force = |k: u64| pass == 1 && forced == Some(k);
        let mut rng = rng.clone();
        let mut next =
            |k: u64, (p, r): (f64, [f64; 2])| draw_one(&mut rng, if pass == 1 { 0.0 } else { p }, r, force(k));

        let l = &cfg.lung_shadow;
        let (s, a, b) = next(0, pick(l.probability, l.special_probability, l.strength, l.special_strength));
        if s > 0.0 {
            out.lung_shadow = s;
            out.lung_angle_deg = (s as f64 * l.max_angle_deg).min(2.0 * half_angle_deg) as f32;
            out.lung_pleura_depth_mm =
                (l.pleura_depth_mm[0] + (l.pleura_depth_mm[1] - l.pleura_depth_mm[0]) * a) as f32;
        }
        let _ = b;
        let c = &cfg.low_contrast;
        let (s, _, _) = next(1, pick(c.probability, c.special_probability, c.strength, c.special_strength));
        if s > 0.0 {
            out.low_contrast = s;
        }
        let d = &cfg.dropout;
        let (s, a, _) = next(2, pick(d.probability, d.special_probability, d.strength, d.special_strength));
        if s > 0.0 {
            out.dropout = s;
            out.dropout_side = match d.side {
                DropoutSide::Random if a < 0.5 => DropoutSide::Right,
                DropoutSide::Random if a < 0.75 => DropoutSide::Left,
                DropoutSide::Random => DropoutSide::Both,
                side => side,
            };
        }
        let k = &cfg.clutter;
        let (s, _, _) = next(3, pick(k.probability, k.special_probability, k.strength, k.special_strength));
        if s > 0.0 {
            out.clutter = s;
        }
        let g = &cfg.gain;
        let (s, a, _) = next(4, pick(g.probability, g.special_probability, g.strength, g.special_strength));
        if s > 0.0 {
            let sign = if a < 0.5 { -1.0 } else { 1.0 };
            out.gain_db = (sign * s as f64 * g.max_db) as f32;
            if out.gain_db == 0.0 {
                out.gain_db = sign as f32 * 1e-3;
            }
        }
        any = out.any();
        if any || !special {
            break;
        }
    }
    debug_assert!(any || !special);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_reproducible_and_special_forces_one() {
        let mut cfg = ArtifactsConfig::default();
        assert_eq!(draw(&cfg, false, 5, 40.0), draw(&cfg, false, 5, 40.0));
        cfg.lung_shadow.special_probability = 0.0;
        cfg.low_contrast.special_probability = 0.0;
        cfg.dropout.special_probability = 0.0;
        cfg.clutter.special_probability = 0.0;
        cfg.gain.special_probability = 0.0;
        let mut counts = [0usize; 5];
        for seed in 0..200 {
            let a = draw(&cfg, true, seed, 40.0);
            assert_eq!(a.tags().len(), 1, "seed {seed}: {a:?}");
            counts[ARTIFACT_TAGS.iter().position(|t| *t == a.tags()[0]).unwrap_or(0)] += 1;
        }
        assert!(counts.iter().all(|&c| c > 10), "{counts:?}");
        let none = ArtifactsConfig {
            lung_shadow: super::super::LungShadowConfig { probability: 0.0, ..Default::default() },
            low_contrast: super::super::LowContrastConfig { probability: 0.0, ..Default::default() },
            dropout: super::super::DropoutConfig { probability: 0.0, ..Default::default() },
            clutter: super::super::ClutterConfig { probability: 0.0, ..Default::default() },
            gain: super::super::GainConfig { probability: 0.0, ..Default::default() },
        };
        assert!(!draw(&none, false, 9, 40.0).any());
    }
}
