//! Where the SRG nodes sit: the pooled node lattice of a feature map, each node centre mapped
//! back through the letterbox to the source image and on to polar coordinates (docs/spec.md Sec. 2),
//! and the pairwise node offsets `(dtheta_pq, dr_pq)` of the local relation scorer.
use crate::seg::postprocess::Letterbox;
use crate::sim::SectorGeometry;
use std::f64::consts::PI;

/// Node lattice `(H', W') = (min(nodes_hw, H), min(nodes_hw, W))` of an `(H, W)` feature map:
/// adaptive average pooling down to `nodes_hw`, the native size where the map is smaller.
pub(crate) fn lattice_hw(feat_hw: (i64, i64), nodes_hw: usize) -> (i64, i64) {
    let n = nodes_hw as i64;
    (feat_hw.0.min(n), feat_hw.1.min(n))
}

/// Centre of adaptive-average-pooling bin `i` of `bins` over `len` cells, in continuous cell
/// coordinates (cell `k` spans `[k, k + 1)`): PyTorch's bin is `[floor(i len / bins),
/// ceil((i + 1) len / bins))`.
pub(super) fn pool_bin_centre(i: i64, bins: i64, len: i64) -> f64 {
    let start = (i * len).div_euclid(bins);
    let end = ((i + 1) * len + bins - 1).div_euclid(bins);
    (start + end) as f64 / 2.0
}

/// Polar coordinates `(r, theta)` of every node centre, row-major (`n = i W' + j`).
///
/// The feature map `(H, W)` at `stride` covers the network input `(H stride, W stride)`, which is
/// taken to be the source image of `sector` letterboxed into it (as [`Letterbox`] does; no padding
/// when the sizes agree). A node centre goes from feature cells to input pixels (`x stride`), back
/// through the letterbox to source pixels, to the probe-frame point `(x, z)` and so to
/// `r = sqrt(x^2 + z^2) / D`, `theta = atan2(x, z)`. Centres in the padding or outside the sector
/// keep their (extrapolated) coordinates: the geometry stays smooth over the whole lattice.
pub(crate) fn node_polar(
    sector: &SectorGeometry,
    feat_hw: (i64, i64),
    nodes: (i64, i64),
    stride: i64,
) -> Vec<(f64, f64)> {
    let src_hw = (sector.height as i64, sector.width as i64);
    let dst_hw = (feat_hw.0 * stride, feat_hw.1 * stride);
    let (scale, pad_top, pad_left) = match Letterbox::new(src_hw, dst_hw, true) {
        Ok(lb) => (lb.scale, lb.pad_top as f64, lb.pad_left as f64),
        // Empty maps have no nodes; keep the source frame for anything degenerate.
        Err(_) => (1.0, 0.0, 0.0),
    };
    let mut out = Vec::with_capacity((nodes.0 * nodes.1).max(0) as usize);
    for i in 0..nodes.0 {
        let row_src = (pool_bin_centre(i, nodes.0, feat_hw.0) * stride as f64 - pad_top) / scale;
        for j in 0..nodes.1 {
            let col_src = (pool_bin_centre(j, nodes.1, feat_hw.1) * stride as f64 - pad_left) / scale;
            // Continuous coordinate c is pixel index c - 0.5 in the geometry's convention.
            let (x, z) = (sector.x_of_col(col_src - 0.5), sector.z_of_row(row_src - 0.5));
            out.push(sector.polar_of_probe(x, z));
        }
    }
    out
}

/// Wrapped angular offset `atan2(sin(a - b), cos(a - b))` in `(-pi, pi]`.
pub(super) fn wrapped_angle_diff(a: f64, b: f64) -> f64 {
    let d = a - b;
    d.sin().atan2(d.cos())
}

/// Pairwise offsets, row-major over `(p, q)`: `[dtheta_pq, dr_pq]` with
/// `dtheta_pq = atan2(sin(theta_p - theta_q), cos(theta_p - theta_q))`, `dr_pq = r_p - r_q`.
pub(crate) fn pair_offsets(polar: &[(f64, f64)]) -> Vec<[f64; 2]> {
    let mut out = Vec::with_capacity(polar.len() * polar.len());
    for &(rp, tp) in polar {
        for &(rq, tq) in polar {
            out.push([wrapped_angle_diff(tp, tq), rp - rq]);
        }
    }
    out
}

/// Bin of `value` among `bins` uniform bins over `[-max_abs, max_abs]` (clamped; nearest bin
/// centre, `floor(x + 0.5)`), so 0 falls in the centre bin when `bins` is odd.
pub(super) fn offset_bin(value: f64, max_abs: f64, bins: usize) -> i64 {
    if bins <= 1 {
        return 0;
    }
    let u = (value.clamp(-max_abs, max_abs) / max_abs + 1.0) / 2.0; // [0, 1]
    ((u * (bins - 1) as f64 + 0.5).floor() as i64).clamp(0, bins as i64 - 1)
}

/// Range of the binned offsets: `dtheta` over `[-2 theta_h, 2 theta_h]` (capped at pi), `dr`
/// over `[-1, 1]`.
pub(super) fn offset_ranges(sector: &SectorGeometry) -> (f64, f64) {
    ((2.0 * sector.half_angle_rad()).min(PI), 1.0)
}

/// Flat index `bin(dtheta) * bins + bin(dr)` into a `bins x bins` table, per pair.
pub(crate) fn table_index(offsets: &[[f64; 2]], sector: &SectorGeometry, bins: usize) -> Vec<i64> {
    let (max_dtheta, max_dr) = offset_ranges(sector);
    offsets
        .iter()
        .map(|&[dt, dr]| offset_bin(dt, max_dtheta, bins) * bins as i64 + offset_bin(dr, max_dr, bins))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_follow_adaptive_pooling() {
        // 24 cells into 16 bins: bin 0 = [0, 2), bin 1 = [1, 3), bin 15 = [22, 24).
        assert_eq!(pool_bin_centre(0, 16, 24), 1.0);
        assert_eq!(pool_bin_centre(1, 16, 24), 2.0);
        assert_eq!(pool_bin_centre(15, 16, 24), 23.0);
        // native size: the centre of each cell
        assert_eq!(pool_bin_centre(3, 8, 8), 3.5);
        assert_eq!(lattice_hw((32, 32), 16), (16, 16));
        assert_eq!(lattice_hw((8, 12), 16), (8, 12));
    }

    #[test]
    fn polar_of_nodes_matches_pixel_geometry() {
        let g = SectorGeometry::default();
        // P3 at 256: 32x32 cells pooled to 16x16 -> node centres on pixel boundaries 16k + 8.
        let polar = node_polar(&g, (32, 32), (16, 16), 8);
        assert_eq!(polar.len(), 256);
        // node (0, 7): rows [0, 16), cols [112, 128): centre (8, 120) continuous = pixel (7.5, 119.5)
        let (x, z) = (g.x_of_col(119.5), g.z_of_row(7.5));
        let want = g.polar_of_probe(x, z);
        assert!((polar[7].0 - want.0).abs() < 1e-12 && (polar[7].1 - want.1).abs() < 1e-12);
        // symmetric about the beam axis, theta positive to the right, r growing with depth
        let (l, r) = (polar[16 * 5 + 3], polar[16 * 5 + 12]);
        assert!((l.0 - r.0).abs() < 1e-12 && (l.1 + r.1).abs() < 1e-12 && r.1 > 0.0);
        assert!(polar[16 * 15 + 8].0 > polar[16 * 2 + 8].0);
        // the deepest centre row sits at 248 px of 256: r = 248/256 (x = 8 sx)
        let axis = g.polar_of_probe(g.x_of_col(127.5 + 8.0), g.z_of_row(247.5));
        assert!((polar[16 * 15 + 8].0 - axis.0).abs() < 1e-12);
    }

    #[test]
    fn letterboxed_input_maps_back_to_the_source() {
        // 128x256 source in a 256x256 input: scale 1, 64 rows of padding on top.
        let g = SectorGeometry {
            height: 128,
            width: 256,
            ..Default::default()
        };
        let polar = node_polar(&g, (8, 8), (8, 8), 32);
        // node (2, 4): input centre (80, 144) -> source (16, 144)
        let want = g.polar_of_probe(g.x_of_col(143.5), g.z_of_row(15.5));
        let got = polar[2 * 8 + 4];
        assert!((got.0 - want.0).abs() < 1e-12 && (got.1 - want.1).abs() < 1e-12);
        // row 0 lies in the padding, above the apex: z < 0
        assert!(polar[4].1.abs() > std::f64::consts::FRAC_PI_2);
    }

    #[test]
    fn offsets_wrap_and_bin() {
        let d = wrapped_angle_diff(3.0, -3.0);
        assert!((d - (6.0 - 2.0 * PI)).abs() < 1e-12);
        let off = pair_offsets(&[(0.5, 0.1), (0.25, -0.2)]);
        assert_eq!(off.len(), 4);
        assert_eq!(off[0], [0.0, 0.0]);
        assert!((off[1][0] - 0.3).abs() < 1e-12 && (off[1][1] - 0.25).abs() < 1e-12);
        assert!((off[2][0] + 0.3).abs() < 1e-12);
        assert_eq!(
            [
                offset_bin(0.0, 1.0, 31),
                offset_bin(-5.0, 1.0, 31),
                offset_bin(5.0, 1.0, 31)
            ],
            [15, 0, 30]
        );
        assert_eq!(offset_bin(1.0 / 30.0 + 1e-9, 1.0, 31), 16);
        assert_eq!(offset_bin(0.3, 1.0, 1), 0);
        let g = SectorGeometry::default();
        assert_eq!(table_index(&[[0.0, 0.0]], &g, 31), vec![15 * 31 + 15]);
    }
}
