//! Sector geometry of the phased-array image (spec §2): pixels <-> probe-frame points <-> polar.

use serde::{Deserialize, Serialize};

/// Image size and sector shape. The image plane is the x-z plane of the probe frame; the sector
/// apex (probe origin) is at the top centre of the image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SectorGeometry {
    /// Image rows (H).
    pub height: usize,
    /// Image columns (W).
    pub width: usize,
    /// Imaging depth D in mm.
    pub depth_mm: f64,
    /// Half opening angle in degrees.
    pub half_angle_deg: f64,
}

impl Default for SectorGeometry {
    fn default() -> Self {
        Self {
            height: 256,
            width: 256,
            depth_mm: 160.0,
            half_angle_deg: 40.0,
        }
    }
}

impl SectorGeometry {
    pub fn with_size(height: usize, width: usize) -> Self {
        Self {
            height,
            width,
            ..Default::default()
        }
    }
    pub fn half_angle_rad(&self) -> f64 {
        self.half_angle_deg.to_radians()
    }
    /// Axial pixel size (mm per row).
    pub fn sz_mm(&self) -> f64 {
        self.depth_mm / self.height as f64
    }
    /// Lateral pixel size (mm per column).
    pub fn sx_mm(&self) -> f64 {
        2.0 * self.depth_mm * self.half_angle_rad().sin() / self.width as f64
    }
    /// Probe-frame x of the centre of column `j` (mm).
    #[inline]
    pub fn x_of_col(&self, j: f64) -> f64 {
        (j + 0.5 - self.width as f64 / 2.0) * self.sx_mm()
    }
    /// Probe-frame z of the centre of row `i` (mm).
    #[inline]
    pub fn z_of_row(&self, i: f64) -> f64 {
        (i + 0.5) * self.sz_mm()
    }
    /// Probe-frame (x, z) of a pixel centre.
    pub fn pixel_to_probe(&self, row: usize, col: usize) -> (f64, f64) {
        (self.x_of_col(col as f64), self.z_of_row(row as f64))
    }
    /// Fractional pixel (row, col) of a probe-frame point in the image plane.
    pub fn probe_to_pixel(&self, x: f64, z: f64) -> (f64, f64) {
        (z / self.sz_mm() - 0.5, x / self.sx_mm() + self.width as f64 / 2.0 - 0.5)
    }
    /// Polar coordinates (r in `[0, 1]` of depth, theta in rad, positive to the image right).
    #[inline]
    pub fn polar_of_probe(&self, x: f64, z: f64) -> (f64, f64) {
        ((x * x + z * z).sqrt() / self.depth_mm, x.atan2(z))
    }
    /// Polar coordinates of a pixel centre.
    pub fn polar_of_pixel(&self, row: usize, col: usize) -> (f64, f64) {
        let (x, z) = self.pixel_to_probe(row, col);
        self.polar_of_probe(x, z)
    }
    pub fn inside_probe(&self, x: f64, z: f64) -> bool {
        (x * x + z * z).sqrt() <= self.depth_mm && x.atan2(z).abs() <= self.half_angle_rad()
    }
    pub fn inside_pixel(&self, row: usize, col: usize) -> bool {
        let (x, z) = self.pixel_to_probe(row, col);
        self.inside_probe(x, z)
    }
    /// Per row, the half-open column span `[j0, j1)` of pixels inside the sector (the sector is
    /// convex along every row, so one span per row is exact).
    pub fn row_spans(&self) -> Vec<(usize, usize)> {
        (0..self.height)
            .map(|i| {
                let mut j0 = self.width;
                let mut j1 = 0;
                for j in 0..self.width {
                    if self.inside_pixel(i, j) {
                        j0 = j0.min(j);
                        j1 = j + 1;
                    }
                }
                if j1 == 0 {
                    (0, 0)
                } else {
                    (j0, j1)
                }
            })
            .collect()
    }
    /// Sector mask, row-major, 1 inside and 0 outside.
    pub fn sector_mask(&self) -> Vec<u8> {
        let mut m = vec![0u8; self.height * self.width];
        for (i, (j0, j1)) in self.row_spans().into_iter().enumerate() {
            m[i * self.width + j0..i * self.width + j1].fill(1);
        }
        m
    }
    /// Scale of the minimum visible area for this image size (spec §3: 40 px at 256x256).
    pub fn area_scale(&self) -> f64 {
        (self.height * self.width) as f64 / (256.0 * 256.0)
    }
    pub fn validate(&self) -> Result<(), GeometryError> {
        let (height, width) = (self.height, self.width);
        if height < 8 || width < 8 || height > 4096 || width > 4096 {
            return Err(GeometryError::Size { height, width });
        }
        if !(self.depth_mm.is_finite() && self.depth_mm > 0.0) {
            return Err(GeometryError::Depth(self.depth_mm));
        }
        if !(self.half_angle_deg > 0.0 && self.half_angle_deg < 89.0) {
            return Err(GeometryError::HalfAngle(self.half_angle_deg));
        }
        Ok(())
    }
}

/// An invalid sector geometry, naming the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("image size {height}x{width} outside 8..4096")]
    Size { height: usize, width: usize },
    #[error("depth_mm must be > 0, got {0}")]
    Depth(f64),
    #[error("half_angle_deg must be in (0, 89), got {0}")]
    HalfAngle(f64),
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn pixel_round_trip_and_polar() {
        let g = SectorGeometry::default();
        let (x, z) = g.pixel_to_probe(100, 37);
        let (r, c) = g.probe_to_pixel(x, z);
        assert!((r - 100.0).abs() < 1e-9 && (c - 37.0).abs() < 1e-9);
        let (rad, th) = g.polar_of_probe(0.0, 80.0);
        assert!((rad - 0.5).abs() < 1e-12 && th.abs() < 1e-12);
        let (_, th) = g.polar_of_probe(10.0, 10.0);
        assert!((th - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    }
    #[test]
    fn spans_match_mask() {
        let g = SectorGeometry::with_size(64, 64);
        let spans = g.row_spans();
        for (i, span) in spans.iter().enumerate().take(64) {
            for j in 0..64 {
                let inside = j >= span.0 && j < span.1;
                assert_eq!(inside, g.inside_pixel(i, j), "row {i} col {j}");
            }
        }
        // top-centre apex: first row narrow, deep rows wide, corners outside
        assert!(spans[0].1 - spans[0].0 <= 4);
        assert!(!g.inside_pixel(63, 0));
    }
}
