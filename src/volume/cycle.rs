//! The cardiac cycle of a phantom: normalised volume curves of the chambers over one beat, valve
//! states, the timing at a heart rate, and the per-seed functional parameters (docs/anatomy.md,
//! "The beating heart").
//!
//! Phase `psi` in `[0, 1)` of the *resting* cycle (72 bpm): 0 = end-diastole (ED, the R wave,
//! right after the atrial kick: ventricles largest, atria smallest), [`ES_PHASE`] = end-systole
//! (ventricles smallest). The curves follow the textbook Wiggers sequence for a normal adult:
//!
//! | `psi` | event | ventricles | atria | AV valves (MV, TV) | aortic valve |
//! |---|---|---|---|---|---|
//! | 0 - 0.05 | isovolumic contraction | ED volume | filling starts | closed | closed |
//! | 0.05 - 0.35 | ejection | fall to ES volume | fill (reservoir) | closed | open |
//! | 0.35 - 0.43 | isovolumic relaxation | ES volume | largest | closed | closed |
//! | 0.43 - 0.60 | rapid filling (E wave) | 75 % of the refill | empty passively (conduit) | open | closed |
//! | 0.60 - 0.82 | diastasis | 5 % more | nearly constant | open | closed |
//! | 0.82 - 0.97 | atrial contraction (A wave) | the last 20 % | empty actively (booster) | open | closed |
//! | 0.97 - 1 | pre-systole | ED volume | smallest | closing | closed |
//!
//! Every seed draws its own function (a separate random stream, so the still anatomy is the one
//! [`super::phantom::generate`] has always drawn): LV ejection fraction 0.50-0.70 and long-axis
//! shortening 12-18 % (the mitral annulus descends towards the fixed apex), RV ejection fraction
//! 0.45-0.62 with 15-22 % long-axis shortening (the tricuspid annulus moves more than the mitral
//! one), and atrial total emptying fractions (LA 0.40-0.55, RA 0.35-0.50) taken from the phantom's
//! atria as their smallest (ED) size.

use crate::util::rng;
use rand::RngExt;
use serde::{Deserialize, Serialize};

/// End-systole in the resting cycle.
pub const ES_PHASE: f64 = 0.35;
/// The heart rate of the resting cycle (bpm): phases given without a rate refer to it.
pub(crate) const REST_BPM: f64 = 72.0;

/// Piecewise-linear knots `(psi, value)` smoothed with a cosine between knots (continuous,
/// flat at the knots, so velocities vanish at the valve events as the volumes' do).
fn smooth_knots(knots: &[(f64, f64)], psi: f64) -> f64 {
    let psi = psi.rem_euclid(1.0);
    for w in knots.windows(2) {
        let ((p0, v0), (p1, v1)) = (w[0], w[1]);
        if psi >= p0 && psi <= p1 {
            let t = if p1 > p0 { (psi - p0) / (p1 - p0) } else { 1.0 };
            let s = 0.5 - 0.5 * (std::f64::consts::PI * t).cos();
            return v0 + (v1 - v0) * s;
        }
    }
    knots.last().map(|k| k.1).unwrap_or(0.0)
}

/// Ventricular contraction `c(psi)` in `[0, 1]`: 0 at ED, 1 at ES; the ventricular volume is
/// `EDV - (EDV - ESV) c`.
pub(crate) fn ventricular_contraction(psi: f64) -> f64 {
    smooth_knots(
        &[
            (0.0, 0.0),
            (0.05, 0.0),
            (ES_PHASE, 1.0),
            (0.43, 1.0),
            (0.60, 0.25),
            (0.82, 0.20),
            (0.97, 0.0),
            (1.0, 0.0),
        ],
        psi,
    )
}

/// Atrial filling `a(psi)` in `[0, 1]`: 0 at ED (smallest, right after the atrial kick), 1 at
/// the opening of the AV valves (largest); the atrial volume is `Vmin + (Vmax - Vmin) a`.
pub(crate) fn atrial_filling(psi: f64) -> f64 {
    smooth_knots(
        &[
            (0.0, 0.0),
            (0.05, 0.05),
            (ES_PHASE, 0.92),
            (0.43, 1.0),
            (0.60, 0.45),
            (0.82, 0.40),
            (0.97, 0.0),
            (1.0, 0.0),
        ],
        psi,
    )
}

/// Whether the AV valves (mitral, tricuspid) are open: during ventricular filling.
pub(crate) fn av_valves_open(psi: f64) -> bool {
    let psi = psi.rem_euclid(1.0);
    (0.43..0.97).contains(&psi)
}

/// Whether the aortic valve is open: during ejection.
#[cfg(test)]
pub(crate) fn aortic_valve_open(psi: f64) -> bool {
    let psi = psi.rem_euclid(1.0);
    (0.05..ES_PHASE).contains(&psi)
}

/// The resting-cycle phase of the fraction `frac` of a beat at `bpm`. Systole shortens less than
/// diastole when the heart beats faster: its duration is `0.35 * 60 / 72 s * sqrt(RR / RR_rest)`
/// (the square-root law of electromechanical systole with the RR interval), so at 110 bpm it
/// takes 0.43 of the beat and at 50 bpm 0.29. The systolic part of the beat maps linearly onto
/// `[0, ES_PHASE]` and the diastolic part onto `[ES_PHASE, 1)`.
pub(crate) fn resting_phase(frac: f64, bpm: f64) -> f64 {
    let frac = frac.rem_euclid(1.0);
    // a time on a beat boundary up to rounding is that beat's end-diastole
    let frac = if !(1e-9..1.0 - 1e-9).contains(&frac) { 0.0 } else { frac };
    let es = es_fraction(bpm);
    if frac < es {
        frac / es * ES_PHASE
    } else {
        ES_PHASE + (frac - es) / (1.0 - es) * (1.0 - ES_PHASE)
    }
}

/// The fraction of a beat at `bpm` at which the resting-cycle phase `psi` falls: the inverse of
/// `resting_phase`, in `[0, 1)`.
pub fn beat_fraction(psi: f64, bpm: f64) -> f64 {
    let psi = psi.rem_euclid(1.0);
    let es = es_fraction(bpm);
    if psi < ES_PHASE {
        psi / ES_PHASE * es
    } else {
        es + (psi - ES_PHASE) / (1.0 - ES_PHASE) * (1.0 - es)
    }
}

/// End-systole as a fraction of the beat at `bpm` (see [`resting_phase`]).
pub(crate) fn es_fraction(bpm: f64) -> f64 {
    let rr = 60.0 / bpm;
    let rr_rest = 60.0 / REST_BPM;
    (ES_PHASE * rr_rest * (rr / rr_rest).sqrt() / rr).clamp(0.15, 0.6)
}

/// The cardiac phase (resting cycle) of time `t_s` on a heart beating at `bpm` from ED at 0.
pub fn phase_at(t_s: f64, bpm: f64) -> f64 {
    resting_phase(t_s * bpm / 60.0, bpm)
}

/// The functional parameters of one seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CycleParams {
    pub lv_ejection_fraction: f64,
    /// Fractional shortening of the LV cavity's long axis at ES.
    pub lv_long_shortening: f64,
    pub rv_ejection_fraction: f64,
    pub rv_long_shortening: f64,
    /// `(Vmax - Vmin) / Vmax` of the atria.
    pub la_emptying_fraction: f64,
    pub ra_emptying_fraction: f64,
}

impl CycleParams {
    /// The parameters of `seed` (their own random stream: the still anatomy is unchanged).
    pub fn of_seed(seed: u64) -> Self {
        let mut r = rng(seed, 0xbea7);
        Self {
            lv_ejection_fraction: r.random_range(0.50..0.70),
            lv_long_shortening: r.random_range(0.12..0.18),
            rv_ejection_fraction: r.random_range(0.45..0.62),
            rv_long_shortening: r.random_range(0.15..0.22),
            la_emptying_fraction: r.random_range(0.40..0.55),
            ra_emptying_fraction: r.random_range(0.35..0.50),
        }
    }

    /// The mid-range normal adult heart, used to animate a real (single-phase) volume
    /// ([`super::deform`]): the midpoints of the ranges [`CycleParams::of_seed`] draws the
    /// phantoms' functions from, to two decimals (rounded down): LV EF 0.60 (0.50-0.70), LV
    /// long-axis shortening 0.15 (0.12-0.18), RV EF 0.53 (0.45-0.62), RV shortening 0.18
    /// (0.15-0.22), LA emptying 0.47 (0.40-0.55), RA emptying 0.42 (0.35-0.50).
    pub fn typical() -> Self {
        Self {
            lv_ejection_fraction: 0.60,
            lv_long_shortening: 0.15,
            rv_ejection_fraction: 0.53,
            rv_long_shortening: 0.18,
            la_emptying_fraction: 0.47,
            ra_emptying_fraction: 0.42,
        }
    }
}

/// How a chamber is scaled at one phase: long axis, cross-section, and (atria) every axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ChamberScale {
    /// Long-axis scale of the ventricles (1 at ED).
    pub long: f64,
    /// Cross-section axis scale of the ventricles (1 at ED).
    pub radial: f64,
}

/// Ventricular scales at contraction `c` for ejection fraction `ef` and long-axis shortening
/// `ls`: the cavity volume `1 - ef c` (a prolate ellipsoid's volume goes with `radial^2 long`).
pub(crate) fn ventricle_scale(c: f64, ef: f64, ls: f64) -> ChamberScale {
    let long = 1.0 - ls * c;
    let volume = 1.0 - ef * c;
    ChamberScale {
        long,
        radial: (volume / long).sqrt(),
    }
}

/// Axis scale of an atrium at filling `a`: volume `1 + a (1 / (1 - emptying) - 1)` of its ED size.
pub(crate) fn atrium_scale(a: f64, emptying: f64) -> f64 {
    let vmax = 1.0 / (1.0 - emptying);
    (1.0 + a * (vmax - 1.0)).cbrt()
}

/// A heart beating at `bpm` on a simulated clock: the phase of a frame from its time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeartRate {
    pub bpm: f64,
}

/// A heart rate outside 20-250 bpm (or not a number).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("--heart-rate must be in [20, 250] bpm, got {0}")]
pub struct HeartRateError(pub f64);

impl HeartRate {
    /// Validated `--heart-rate` (20-250 bpm).
    pub fn new(bpm: f64) -> Result<Self, HeartRateError> {
        if !(bpm.is_finite() && (20.0..=250.0).contains(&bpm)) {
            return Err(HeartRateError(bpm));
        }
        Ok(Self { bpm })
    }
    /// The resting-cycle phase at time `t_s`.
    pub fn phase_at(&self, t_s: f64) -> f64 {
        phase_at(t_s, self.bpm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beat_fraction_inverts_the_resting_phase() {
        for bpm in [50.0, 72.0, 110.0] {
            for i in 0..100 {
                let frac = i as f64 / 100.0 + 0.003;
                let psi = resting_phase(frac, bpm);
                assert!((beat_fraction(psi, bpm) - frac).abs() < 1e-12, "{bpm} bpm, {frac}");
            }
            assert!((beat_fraction(ES_PHASE, bpm) - es_fraction(bpm)).abs() < 1e-12);
        }
    }

    #[test]
    fn curves_have_their_events_where_the_table_says() {
        assert_eq!(ventricular_contraction(0.0), 0.0);
        assert!((ventricular_contraction(ES_PHASE) - 1.0).abs() < 1e-12);
        assert_eq!(atrial_filling(0.0), 0.0);
        // ventricles smallest at ES, atria largest at the AV valves' opening
        let grid: Vec<f64> = (0..1000).map(|i| i as f64 / 1000.0).collect();
        let vmax = grid.iter().map(|&p| ventricular_contraction(p)).fold(0.0, f64::max);
        assert!((vmax - 1.0).abs() < 1e-9);
        let amax = grid
            .iter()
            .copied()
            .max_by(|a, b| atrial_filling(*a).total_cmp(&atrial_filling(*b)))
            .unwrap();
        assert!((amax - 0.43).abs() < 0.01, "{amax}");
        // continuous: no jump between neighbouring phases, and periodic
        for w in grid.windows(2) {
            assert!((ventricular_contraction(w[1]) - ventricular_contraction(w[0])).abs() < 0.02);
            assert!((atrial_filling(w[1]) - atrial_filling(w[0])).abs() < 0.02);
        }
        assert!((ventricular_contraction(0.9999) - ventricular_contraction(0.0)).abs() < 1e-6);
        // rapid filling carries 75 % of the refill, the atrial kick the last 20 %
        assert!((ventricular_contraction(0.60) - 0.25).abs() < 1e-12);
        assert!(av_valves_open(0.5) && !av_valves_open(0.2) && !av_valves_open(0.0));
        assert!(aortic_valve_open(0.2) && !aortic_valve_open(0.5));
    }

    #[test]
    fn timing_follows_the_heart_rate() {
        assert!((es_fraction(REST_BPM) - ES_PHASE).abs() < 1e-12);
        assert!(
            es_fraction(110.0) > 0.4 && es_fraction(110.0) < 0.46,
            "{}",
            es_fraction(110.0)
        );
        assert!(
            es_fraction(50.0) > 0.27 && es_fraction(50.0) < 0.31,
            "{}",
            es_fraction(50.0)
        );
        for bpm in [50.0, 72.0, 110.0] {
            assert!(resting_phase(0.0, bpm).abs() < 1e-12);
            assert!((resting_phase(es_fraction(bpm), bpm) - ES_PHASE).abs() < 1e-12);
            // one beat later the phase repeats
            let beat = 60.0 / bpm;
            assert!((phase_at(0.3 * beat, bpm) - phase_at(1.3 * beat, bpm)).abs() < 1e-9);
        }
    }

    #[test]
    fn volumes_follow_the_drawn_fractions() {
        for seed in [1u64, 7, 106, 120] {
            let p = CycleParams::of_seed(seed);
            let es = ventricle_scale(1.0, p.lv_ejection_fraction, p.lv_long_shortening);
            let v = es.radial * es.radial * es.long;
            assert!((v - (1.0 - p.lv_ejection_fraction)).abs() < 1e-12);
            assert!(es.radial < 1.0 && es.long < 1.0);
            let la = atrium_scale(1.0, p.la_emptying_fraction).powi(3);
            assert!((1.0 - 1.0 / la - p.la_emptying_fraction).abs() < 1e-12);
        }
        assert_eq!(CycleParams::of_seed(3), CycleParams::of_seed(3));
        assert_ne!(CycleParams::of_seed(3), CycleParams::of_seed(4));
    }
}
