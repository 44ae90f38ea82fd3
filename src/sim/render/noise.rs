//! Hash-based noise: lattice values hashed from integer coordinates and a seed, so a noise field is
//! a pure function of position (fixed to the anatomy when the position is in world millimetres)
//! and the same inputs always give the same bits. No tables, no allocation.

const PX: u64 = 0x9E37_79B9_7F4A_7C15;
const PY: u64 = 0xC2B2_AE3D_27D4_EB4F;
const PZ: u64 = 0x1656_67B1_9E37_79F9;
/// Maps a 32-bit signed integer to [-1, 1).
const I32_TO_UNIT: f32 = 1.0 / 2_147_483_648.0;
/// Scales a uniform [-1, 1) component (variance 1/3) to variance 1/2, so |z|^2 has mean 1.
const UNIFORM_TO_HALF_VAR: f32 = 1.224_744_9; // sqrt(3/2)

/// MurmurHash3's 64-bit finaliser: a cheap bijective avalanche.
#[inline(always)]
pub(super) fn mix64(mut h: u64) -> u64 {
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    h = h.wrapping_mul(0xC4CE_B9FE_1A85_EC53);
    h ^ (h >> 33)
}

/// One multiply-xorshift round: enough mixing for lattice values whose inputs are already
/// products with large odd constants (the per-sample hot path; [`mix64`] elsewhere).
#[inline(always)]
fn mix_fast(v: u64) -> u64 {
    let h = (v ^ (v >> 32)).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^ (h >> 32)
}

/// Two independent uniform values in [-1, 1) from one hash.
#[inline(always)]
fn unit_pair(h: u64) -> (f32, f32) {
    (
        (h >> 32) as u32 as i32 as f32 * I32_TO_UNIT,
        h as u32 as i32 as f32 * I32_TO_UNIT,
    )
}

/// A zero-mean complex value with E|z|^2 = 1 from an index hash (for noise not tied to anatomy).
#[inline(always)]
pub(super) fn complex_white(index: u64, seed: u64) -> (f32, f32) {
    let (a, b) = unit_pair(mix64(index.wrapping_mul(PX) ^ seed));
    (a * UNIFORM_TO_HALF_VAR, b * UNIFORM_TO_HALF_VAR)
}

/// `floor(x)` as an integer without a libm call (the SSE2 baseline has no rounding instruction).
/// Exact for |x| < 2^31; saturates beyond (callers bound-check the result).
#[inline(always)]
pub(super) fn fast_floor(x: f32) -> i32 {
    let i = x as i32;
    i - ((i as f32) > x) as i32
}

#[inline(always)]
fn lattice_base(p: [f32; 3]) -> ([u64; 3], [f32; 3]) {
    let i = [fast_floor(p[0]), fast_floor(p[1]), fast_floor(p[2])];
    let f = [p[0] - i[0] as f32, p[1] - i[1] as f32, p[2] - i[2] as f32];
    let i = i.map(|v| v as i64 as u64);
    ([i[0].wrapping_mul(PX), i[1].wrapping_mul(PY), i[2].wrapping_mul(PZ)], f)
}

/// Complex value noise at lattice coordinates `p` (position / cell size): trilinear interpolation
/// of hashed complex lattice values, divided by the root of the summed squared weights so that
/// E|z|^2 = 1 everywhere (no variance dip between lattice points) while staying continuous in `p`.
#[inline]
pub(super) fn complex_value_noise(p: [f32; 3], seed: u64) -> (f32, f32) {
    let ([hx, hy, hz], [fx, fy, fz]) = lattice_base(p);
    let wx = [1.0 - fx, fx];
    let wy = [1.0 - fy, fy];
    let wz = [1.0 - fz, fz];
    let (mut re, mut im) = (0.0f32, 0.0f32);
    for (dz, &w_z) in wz.iter().enumerate() {
        let hz = hz.wrapping_add(PZ.wrapping_mul(dz as u64)) ^ seed;
        for (dy, &w_y) in wy.iter().enumerate() {
            let hyz = hy.wrapping_add(PY.wrapping_mul(dy as u64)) ^ hz;
            let w_yz = w_y * w_z;
            for (dx, &w_x) in wx.iter().enumerate() {
                let (a, b) = unit_pair(mix_fast(hx.wrapping_add(PX.wrapping_mul(dx as u64)) ^ hyz));
                let w = w_x * w_yz;
                re += w * a;
                im += w * b;
            }
        }
    }
    let q = (wx[0] * wx[0] + wx[1] * wx[1]) * (wy[0] * wy[0] + wy[1] * wy[1]) * (wz[0] * wz[0] + wz[1] * wz[1]);
    let k = UNIFORM_TO_HALF_VAR / q.sqrt();
    (re * k, im * k)
}

/// Smooth real value noise in [-1, 1] at lattice coordinates `p`: smoothstep-faded trilinear
/// interpolation of hashed lattice values (used for the coarse echogenicity texture).
#[inline]
pub(super) fn smooth_value_noise(p: [f32; 3], seed: u64) -> f32 {
    let ([hx, hy, hz], f) = lattice_base(p);
    let s = f.map(|t| t * t * (3.0 - 2.0 * t));
    let mut acc = 0.0f32;
    for dz in 0..2u64 {
        let hz = hz.wrapping_add(PZ.wrapping_mul(dz)) ^ seed;
        let w_z = if dz == 0 { 1.0 - s[2] } else { s[2] };
        for dy in 0..2u64 {
            let hyz = hy.wrapping_add(PY.wrapping_mul(dy)) ^ hz;
            let w_yz = w_z * if dy == 0 { 1.0 - s[1] } else { s[1] };
            for dx in 0..2u64 {
                let v = unit_pair(mix64(hx.wrapping_add(PX.wrapping_mul(dx)) ^ hyz)).0;
                acc += w_yz * if dx == 0 { 1.0 - s[0] } else { s[0] } * v;
            }
        }
    }
    acc
}

/// Smooth 1D value noise in [-1, 1] at lattice coordinate `t`.
#[inline]
pub(super) fn smooth_noise_1d(t: f32, seed: u64) -> f32 {
    let f = fast_floor(t);
    let s = t - f as f32;
    let s = s * s * (3.0 - 2.0 * s);
    let i = f as i64 as u64;
    let a = unit_pair(mix64(i.wrapping_mul(PX) ^ seed)).0;
    let b = unit_pair(mix64(i.wrapping_add(1).wrapping_mul(PX) ^ seed)).0;
    a + (b - a) * s
}

/// SplitMix64: the per-frame decision stream (artifact draws). Deterministic from its seed.
#[derive(Debug, Clone)]
pub(super) struct SplitMix64(u64);

impl SplitMix64 {
    pub(super) fn new(seed: u64) -> Self {
        Self(seed)
    }
    pub(super) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(PX);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub(super) fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn complex_noise_has_unit_power_and_is_continuous() {
        let (mut p2, mut n) = (0.0f64, 0);
        for i in 0..20_000 {
            let t = i as f32 * 0.137;
            let (a, b) = complex_value_noise([t, t * 0.71 + 3.3, -t * 0.29], 7);
            p2 += (a * a + b * b) as f64;
            n += 1;
        }
        let mean = p2 / n as f64;
        assert!((mean - 1.0).abs() < 0.1, "E|z|^2 = {mean}");
        let a = complex_value_noise([10.3, -4.2, 7.7], 3);
        let b = complex_value_noise([10.3001, -4.2, 7.7], 3);
        assert!((a.0 - b.0).abs() < 0.01 && (a.1 - b.1).abs() < 0.01);
        assert_ne!(
            complex_value_noise([10.3, -4.2, 7.7], 4),
            a,
            "seed selects the realisation"
        );
    }

    #[test]
    fn fast_floor_matches_floor() {
        for x in [-3.5f32, -3.0, -0.2, 0.0, 0.7, 2.0, 2.999, 1e6 + 0.5, -1e6 - 0.5] {
            assert_eq!(fast_floor(x), x.floor() as i32, "{x}");
        }
    }

    #[test]
    fn smooth_noise_is_bounded() {
        for i in 0..5000 {
            let t = i as f32 * 0.173 - 300.0;
            let v = smooth_value_noise([t, -t * 0.5, t * 0.25], 1);
            assert!((-1.0..=1.0).contains(&v));
            assert!((-1.0..=1.0).contains(&smooth_noise_1d(t, 2)));
        }
    }
}
