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
        ARTIFACT_TAGS
            .iter()
            .zip(on)
            .filter(|(_, o)| *o)
            .map(|(t, _)| *t)
            .collect()
    }
    /// True when at least one artifact was applied.
    pub fn any(&self) -> bool {
        !self.tags().is_empty()
    }
}

/// Draw the frame's artifacts from `seed`. With `special`, the special probabilities and strength
/// ranges are used and, when nothing was drawn, one artifact (chosen from the seed) is forced.
///
/// Every artifact always consumes the same three uniforms (on/off, strength, geometry), so each
/// one's draw does not depend on the other artifacts' settings.
pub(super) fn draw(cfg: &ArtifactsConfig, special: bool, seed: u64, half_angle_deg: f64) -> Artifacts {
    let (l, d, g) = (&cfg.lung_shadow, &cfg.dropout, &cfg.gain);
    // (probability, strength range) per artifact, in ARTIFACT_TAGS order.
    let chances = cfg.odds().map(|(_, o)| {
        if special {
            (o.special_probability, o.special_strength)
        } else {
            (o.probability, o.strength)
        }
    });
    let mut rng = SplitMix64::new(seed ^ 0x5EC1_A1CA_5E00_0001);
    let forced = (rng.next_u64() % 5) as usize;
    let uniforms: [[f64; 3]; 5] = std::array::from_fn(|_| [rng.next_f64(), rng.next_f64(), rng.next_f64()]);
    let strength = |a: usize, force: bool| {
        let ((p, [lo, hi]), [u, v, _]) = (chances[a], uniforms[a]);
        // A drawn strength of exactly 0 would read as "off": keep it just above.
        (u < p || force).then(|| (lo + (hi - lo) * v).max(1e-3))
    };
    let mut on: [Option<f64>; 5] = std::array::from_fn(|a| strength(a, false));
    if special && on.iter().all(Option::is_none) {
        on[forced] = strength(forced, true);
    }
    let mut out = Artifacts::default();
    if let Some(s) = on[0] {
        out.lung_shadow = s as f32;
        out.lung_angle_deg = (s * l.max_angle_deg).min(2.0 * half_angle_deg) as f32;
        let [d0, d1] = l.pleura_depth_mm;
        out.lung_pleura_depth_mm = (d0 + (d1 - d0) * uniforms[0][2]) as f32;
    }
    if let Some(s) = on[1] {
        out.low_contrast = s as f32;
    }
    if let Some(s) = on[2] {
        out.dropout = s as f32;
        let a = uniforms[2][2];
        out.dropout_side = match d.side {
            DropoutSide::Random if a < 0.5 => DropoutSide::Right,
            DropoutSide::Random if a < 0.75 => DropoutSide::Left,
            DropoutSide::Random => DropoutSide::Both,
            side => side,
        };
    }
    if let Some(s) = on[3] {
        out.clutter = s as f32;
    }
    if let Some(s) = on[4] {
        let sign = if uniforms[4][2] < 0.5 { -1.0 } else { 1.0 };
        out.gain_db = (sign * s * g.max_db) as f32;
        if out.gain_db == 0.0 {
            // max_db = 0: keep the tag, the change itself is nil.
            out.gain_db = sign as f32 * 1e-3;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_reproducible_and_special_forces_one() {
        let mut cfg = ArtifactsConfig::default();
        assert_eq!(draw(&cfg, false, 5, 40.0), draw(&cfg, false, 5, 40.0));
        cfg.lung_shadow.odds.special_probability = 0.0;
        cfg.low_contrast.odds.special_probability = 0.0;
        cfg.dropout.odds.special_probability = 0.0;
        cfg.clutter.odds.special_probability = 0.0;
        cfg.gain.odds.special_probability = 0.0;
        let mut counts = [0usize; 5];
        for seed in 0..200 {
            let a = draw(&cfg, true, seed, 40.0);
            assert_eq!(a.tags().len(), 1, "seed {seed}: {a:?}");
            counts[ARTIFACT_TAGS.iter().position(|t| *t == a.tags()[0]).unwrap_or(0)] += 1;
        }
        assert!(counts.iter().all(|&c| c > 10), "{counts:?}");
        let mut none = ArtifactsConfig::default();
        none.lung_shadow.odds.probability = 0.0;
        none.low_contrast.odds.probability = 0.0;
        none.dropout.odds.probability = 0.0;
        none.clutter.odds.probability = 0.0;
        none.gain.odds.probability = 0.0;
        assert!(!draw(&none, false, 9, 40.0).any());
    }
}
