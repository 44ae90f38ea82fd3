//! B-mode renderer (spec §7): label volume + probe pose + seed -> mono8 sector image.
//!
//! A convolutional label-map simulator on a polar grid of `beams x samples` (sample-major: row =
//! depth sample, column = beam), scan-converted bilinearly to the Cartesian sector:
//!
//! 1. nearest-neighbour label lookup at every polar sample (real MM-WHS volumes: code 0 = soft tissue);
//! 2. diffuse scatterers: complex value noise hashed from the *world* position (mm / `speckle_cell_mm`)
//!    and the seed, times the tissue's echo amplitude and an anatomy-fixed coarse texture, so speckle
//!    moves with the anatomy under small probe motions and `seed` selects the realisation;
//! 3. specular echoes at impedance jumps, `gain * |r| * cos^n(incidence)`, the incidence angle
//!    between the beam and the in-plane boundary normal (from where the same boundary crosses the
//!    neighbouring beams);
//! 4. round-trip attenuation (dB/cm/MHz) and transmission loss `1 - r^2` accumulated along each beam
//!    (lung and rib therefore cast shadows), receiver noise, near-field clutter, edge dropout;
//! 5. point-spread function: separable Gaussians on the complex (baseband) field, axial fixed,
//!    lateral widening with depth, so the envelope has Rayleigh-like speckle statistics;
//! 6. envelope (light axial video filter), TGC, gain, log compression to the displayed dynamic range;
//! 7. bilinear scan conversion into the sector; pixels outside the sector are 0.
//!
//! All buffers live in [`Renderer`]; a frame allocates nothing. Same inputs and seed give the same
//! bytes. See `docs/renderer.md` for the parameters and what is not modelled.

mod artifacts;
mod config;
mod noise;

pub use artifacts::{Artifacts, ARTIFACT_TAGS};
pub use config::{
    ArtifactOdds, ArtifactsConfig, ClutterConfig, DropoutConfig, DropoutSide, GainConfig, LowContrastConfig,
    LungShadowConfig, RenderConfig, RenderConfigError, TissueParams, TissueTable,
};

use super::{ProbePose, SectorGeometry};
use crate::anatomy::code;
use crate::volume::LabelVolume;
use nalgebra::Vector3;
use noise::{complex_value_noise, complex_white, fast_floor, mix64, smooth_noise_1d, smooth_value_noise};

/// ln(10) / 20: dB to natural-log amplitude.
const DB_TO_NP: f32 = std::f32::consts::LN_10 / 20.0;
/// The coarse texture is evaluated every this many depth samples and interpolated in between.
const TEXTURE_ROW_STEP: usize = 4;
/// Largest lateral kernel radius (beams); the near field is coarser in angle than this allows.
const MAX_LATERAL_RADIUS: usize = 12;
/// Specular echoes: lateral baseline (mm) over which a boundary's direction is measured.
const SPECULAR_BASELINE_MM: f64 = 2.0;
/// Specular echoes: largest beam offset of that baseline (near the apex beams are dense).
const MAX_SPECULAR_K: usize = 8;
/// Specular echoes: how far along a neighbouring beam (mm) the same boundary is looked for.
const SPECULAR_SEARCH_MM: f64 = 5.0;
/// Gaussian kernels are cut at this many sigmas.
const KERNEL_SIGMAS: f64 = 2.5;

/// One output pixel's bilinear read from the polar display buffer.
#[derive(Debug, Clone, Copy)]
struct ScanTap {
    /// Output pixel index (row-major).
    dst: u32,
    /// Polar index of the upper-left neighbour (`s0 * beams + b0`).
    src: u32,
    /// Fractional depth-sample weight of the next row.
    w_s: f32,
    /// Fractional beam weight of the next beam.
    w_b: f32,
}

/// Per-code acoustic tables for one frame (the artifacts may modify them).
#[derive(Debug, Clone)]
struct TissueLut {
    /// Diffuse echo amplitude (linear; myocardium = 1).
    amp: [f32; 256],
    /// Texture depth as natural-log amplitude (texture_db * ln10 / 20).
    texture_np: [f32; 256],
    /// Round-trip attenuation per depth sample (dB).
    att_db_per_sample: [f32; 256],
    /// Acoustic impedance (MRayl).
    z_mrayl: [f32; 256],
}

/// Tissue parameters of a label code (see [`TissueTable`] for the mapping).
fn tissue_of(t: &TissueTable, c: u8) -> (&TissueParams, bool) {
    match c {
        code::RV | code::LV | code::RA | code::LA | code::AO | code::PA => (&t.blood, true),
        code::MYO => (&t.myocardium, false),
        code::MV | code::TV => (&t.valve, false),
        code::CARDIAC_WALL => (&t.cardiac_wall, false),
        code::PERICARDIUM => (&t.pericardium, false),
        code::CHEST_WALL => (&t.chest_wall, false),
        code::LUNG => (&t.lung, false),
        code::SOFT_TISSUE => (&t.soft_tissue, false),
        code::RIB => (&t.rib, false),
        _ => (&t.background, false),
    }
}

/// Unit-energy (sum of squares = 1) sampled Gaussian of standard deviation `sigma` (in samples),
/// cut at [`KERNEL_SIGMAS`] and at `max_radius`.
fn gaussian_kernel(sigma: f64, max_radius: usize) -> Vec<f32> {
    let radius = ((KERNEL_SIGMAS * sigma).ceil() as usize).clamp(1, max_radius);
    let w: Vec<f64> = (0..=2 * radius)
        .map(|k| {
            let d = k as f64 - radius as f64;
            (-0.5 * d * d / (sigma * sigma).max(1e-6)).exp()
        })
        .collect();
    let norm = w.iter().map(|v| v * v).sum::<f64>().sqrt();
    w.iter().map(|v| (v / norm) as f32).collect()
}

/// `dst[i] += w * src[i]` (auto-vectorised).
#[inline]
fn axpy(dst: &mut [f32], src: &[f32], w: f32) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d += w * s;
    }
}

/// The B-mode renderer bound to one sector geometry and configuration.
#[derive(Debug, Clone)]
pub struct Renderer {
    geom: SectorGeometry,
    cfg: RenderConfig,
    beams: usize,
    samples: usize,
    /// Depth-sample spacing (mm).
    dr_mm: f64,
    /// Beam spacing (rad).
    dtheta_rad: f64,
    /// Beam angles (rad), `beams`.
    theta_rad: Vec<f64>,
    /// Sample depths (mm), `samples`.
    r_mm: Vec<f32>,
    /// TGC per depth sample (dB), `samples`.
    tgc_db: Vec<f32>,
    /// Axial kernel (unit energy), odd length.
    axial_kernel: Vec<f32>,
    /// Lateral kernels of all rows, concatenated.
    lateral_kernels: Vec<f32>,
    /// Per row `(offset into lateral_kernels, radius in beams)`.
    lateral_spans: Vec<(usize, usize)>,
    /// Scan-conversion taps of the pixels inside the sector.
    scan: Vec<ScanTap>,
    // Per-frame buffers (sample-major `samples x beams` unless noted).
    labels: Vec<u8>,
    re: Vec<f32>,
    im: Vec<f32>,
    tmp_re: Vec<f32>,
    tmp_im: Vec<f32>,
    /// Coarse texture rows (`samples / TEXTURE_ROW_STEP + 2` rows x beams).
    texture: Vec<f32>,
    /// Per beam: voxel-space direction (voxels per mm) and world direction (cells per mm).
    beam_dir_vox: Vec<[f32; 3]>,
    beam_dir_cell: Vec<[f32; 3]>,
    /// Per beam: accumulated round-trip loss (dB), dropout loss (dB), first lung sample.
    beam_acc_db: Vec<f32>,
    beam_dropout_db: Vec<f32>,
    beam_lung_sample: Vec<usize>,
    /// Per row: dropout patch factor in [0, 1].
    row_patch: Vec<f32>,
    lut: Box<TissueLut>,
    /// Threads of libtorch's OpenMP team the per-sample stages (label lookup, scatterers) run on
    /// ([`Renderer::set_threads`]; 1 by default).
    threads: usize,
}

impl Renderer {
    /// A renderer for `geom` with `cfg`; both are validated.
    pub fn new(geom: SectorGeometry, cfg: RenderConfig) -> Result<Self, RenderConfigError> {
        geom.validate()?;
        cfg.validate()?;
        let (beams, samples) = (cfg.beams, cfg.samples);
        let half = geom.half_angle_rad();
        let dr_mm = geom.depth_mm / samples as f64;
        let dtheta_rad = 2.0 * half / (beams - 1) as f64;
        let theta_rad: Vec<f64> = (0..beams).map(|b| -half + b as f64 * dtheta_rad).collect();
        let r_mm: Vec<f32> = (0..samples).map(|s| ((s as f64 + 0.5) * dr_mm) as f32).collect();
        let tgc_db = r_mm
            .iter()
            .map(|&r| (cfg.tgc_db_per_cm * r as f64 / 10.0) as f32)
            .collect();
        let axial_kernel = gaussian_kernel(cfg.psf_axial_sigma_mm / dr_mm, samples / 2);
        let mut lateral_kernels = Vec::new();
        let mut lateral_spans = Vec::with_capacity(samples);
        for &r in &r_mm {
            let sigma_mm = cfg.psf_lateral_sigma_mm + cfg.psf_lateral_widening * r as f64;
            let sigma_beams = sigma_mm / (r as f64 * dtheta_rad);
            let k = gaussian_kernel(sigma_beams, MAX_LATERAL_RADIUS.min(beams / 2));
            lateral_spans.push((lateral_kernels.len(), k.len() / 2));
            lateral_kernels.extend(k);
        }
        let mut scan = Vec::new();
        for (i, (j0, j1)) in geom.row_spans().into_iter().enumerate() {
            for j in j0..j1 {
                let (x, z) = geom.pixel_to_probe(i, j);
                let fs = ((x * x + z * z).sqrt() / dr_mm - 0.5).clamp(0.0, (samples - 1) as f64);
                let fb = ((x.atan2(z) + half) / dtheta_rad).clamp(0.0, (beams - 1) as f64);
                let (s0, b0) = ((fs as usize).min(samples - 2), (fb as usize).min(beams - 2));
                scan.push(ScanTap {
                    dst: (i * geom.width + j) as u32,
                    src: (s0 * beams + b0) as u32,
                    w_s: (fs - s0 as f64) as f32,
                    w_b: (fb - b0 as f64) as f32,
                });
            }
        }
        let n = beams * samples;
        let lut = Box::new(TissueLut {
            amp: [0.0; 256],
            texture_np: [0.0; 256],
            att_db_per_sample: [0.0; 256],
            z_mrayl: [1.0; 256],
        });
        Ok(Self {
            geom,
            beams,
            samples,
            dr_mm,
            dtheta_rad,
            theta_rad,
            r_mm,
            tgc_db,
            axial_kernel,
            lateral_kernels,
            lateral_spans,
            scan,
            labels: vec![0; n],
            re: vec![0.0; n],
            im: vec![0.0; n],
            tmp_re: vec![0.0; n],
            tmp_im: vec![0.0; n],
            texture: vec![0.0; (samples / TEXTURE_ROW_STEP + 2) * beams],
            beam_dir_vox: vec![[0.0; 3]; beams],
            beam_dir_cell: vec![[0.0; 3]; beams],
            beam_acc_db: vec![0.0; beams],
            beam_dropout_db: vec![0.0; beams],
            beam_lung_sample: vec![usize::MAX; beams],
            row_patch: vec![1.0; samples],
            lut,
            cfg,
            threads: 1,
        })
    }

    /// Run the label lookup and the scatterer field, about 70 % of a frame, on `threads` threads
    /// of libtorch's OpenMP team (`crate::util::omp`; the calling thread is one of them): for the
    /// closed loop, whose segmenter has just used that team and left its workers spinning. Every
    /// sample is computed alone, so any count gives the same bytes. Leave it at 1 (the default)
    /// where renderers already run in parallel (data generation, RL training).
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    pub fn geometry(&self) -> &SectorGeometry {
        &self.geom
    }

    pub fn config(&self) -> &RenderConfig {
        &self.cfg
    }

    /// Render the B-mode image of `vol` under `pose` into `out` (row-major mono8 `H x W`, 0 outside
    /// the sector). `seed` selects the speckle realisation and the artifacts.
    ///
    /// # Panics
    /// When `out.len() != H * W`.
    pub fn render(&mut self, vol: &LabelVolume, pose: &ProbePose, seed: u64, out: &mut [u8]) {
        self.render_with_artifacts(vol, pose, seed, out);
    }

    /// As [`Renderer::render`], also returning the artifacts that were applied.
    ///
    /// # Panics
    /// When `out.len() != H * W`.
    pub fn render_with_artifacts(
        &mut self,
        vol: &LabelVolume,
        pose: &ProbePose,
        seed: u64,
        out: &mut [u8],
    ) -> Artifacts {
        assert_eq!(
            out.len(),
            self.geom.height * self.geom.width,
            "output buffer must be H x W"
        );
        let art = artifacts::draw(
            &self.cfg.artifacts,
            self.cfg.special_case,
            seed,
            self.geom.half_angle_deg,
        );
        let specular_gain = self.build_lut(&art);
        self.sample_labels(vol, pose);
        self.apply_lung(&art);
        self.scatter_field(pose, seed);
        self.add_specular(specular_gain);
        self.propagate(&art, seed);
        self.point_spread();
        self.compress(art.gain_db);
        self.scan_convert(out);
        art
    }

    /// Fill the per-code tables for this frame; returns the linear specular gain.
    fn build_lut(&mut self, art: &Artifacts) -> f32 {
        let t = &self.cfg.tissue;
        let lc = &self.cfg.artifacts.low_contrast;
        let s = art.low_contrast as f64;
        for c in 0..=255u8 {
            let (p, blood) = tissue_of(t, c);
            let echo_db = if blood {
                p.echo_db + s * lc.blood_raise_db
            } else {
                p.echo_db * (1.0 - s * lc.tissue_compress)
            };
            let i = c as usize;
            self.lut.amp[i] = 10f64.powf(echo_db / 20.0) as f32;
            self.lut.texture_np[i] = p.texture_db as f32 * DB_TO_NP;
            self.lut.att_db_per_sample[i] =
                (2.0 * p.atten_db_cm_mhz * self.cfg.frequency_mhz * self.dr_mm / 10.0) as f32;
            self.lut.z_mrayl[i] = p.impedance_mrayl as f32;
        }
        10f64.powf((self.cfg.specular_gain_db - s * lc.specular_drop_db) / 20.0) as f32
    }

    /// Nearest-neighbour labels at the polar samples.
    fn sample_labels(&mut self, vol: &LabelVolume, pose: &ProbePose) {
        let m = vol.voxel_from_world * pose.world_from_probe.to_homogeneous();
        let col = |c: usize| Vector3::new(m[(0, c)], m[(1, c)], m[(2, c)]);
        let (ex, ez) = (col(0), col(2));
        // +0.5: floor becomes round-to-nearest voxel centre.
        let o = (col(3) + Vector3::repeat(0.5)).map(|v| v as f32);
        for (d, &th) in self.beam_dir_vox.iter_mut().zip(&self.theta_rad) {
            let v = ex * th.sin() + ez * th.cos();
            *d = [v.x as f32, v.y as f32, v.z as f32];
        }
        let [nx, ny, nz] = vol.dims.map(|d| d as i64);
        let (sy, sz) = (vol.dims[0], vol.dims[0] * vol.dims[1]);
        let data = &vol.data[..];
        let (b_n, s_n) = (self.beams, self.samples);
        assert_eq!(self.labels.len(), b_n * s_n, "polar label buffer");
        let (dirs, r_mm) = (&self.beam_dir_vox, &self.r_mm);
        let labels = crate::util::omp::SharedMut(self.labels.as_mut_ptr());
        // Beam by beam: consecutive samples read neighbouring voxels (cache friendly); the writes
        // stride through the small polar label buffer. Parts of the team take beams of their own.
        crate::util::omp::parallel_for(b_n, self.threads, &|beams| {
            for b in beams {
                let d = &dirs[b];
                for (s, &r) in r_mm.iter().enumerate() {
                    let (a, bb, c) = (
                        fast_floor(o.x + r * d[0]) as i64,
                        fast_floor(o.y + r * d[1]) as i64,
                        fast_floor(o.z + r * d[2]) as i64,
                    );
                    let v = if (0..nx).contains(&a) && (0..ny).contains(&bb) && (0..nz).contains(&c) {
                        data[a as usize + sy * bb as usize + sz * c as usize]
                    } else {
                        code::BACKGROUND
                    };
                    // SAFETY: s < s_n and b < b_n index the buffer checked above; each part writes
                    // only its own beams' samples, and the loop joins before the buffer is read.
                    unsafe { *labels.get().add(s * b_n + b) = v };
                }
            }
        });
    }

    /// Lung shadow: overwrite the wedge behind the pleura on the left with lung.
    fn apply_lung(&mut self, art: &Artifacts) {
        if art.lung_shadow <= 0.0 {
            return;
        }
        let half = self.geom.half_angle_rad();
        let width = (art.lung_angle_deg as f64).to_radians().max(1e-6);
        let spread = self.cfg.artifacts.lung_shadow.depth_spread_mm;
        for (b, first) in self.beam_lung_sample.iter_mut().enumerate() {
            let u = (self.theta_rad[b] + half) / width;
            *first = if u < 1.0 {
                let depth = art.lung_pleura_depth_mm as f64 + spread * u * u;
                (depth / self.dr_mm) as usize
            } else {
                usize::MAX
            };
        }
        for (s, row) in self.labels.chunks_exact_mut(self.beams).enumerate() {
            for (px, &first) in row.iter_mut().zip(&self.beam_lung_sample) {
                if s >= first {
                    *px = code::LUNG;
                }
            }
        }
    }

    /// Diffuse scatterer field: echo amplitude x texture x anatomy-fixed complex noise.
    fn scatter_field(&mut self, pose: &ProbePose, seed: u64) {
        let inv_cell = 1.0 / self.cfg.speckle_cell_mm;
        let rot = pose.world_from_probe.rotation;
        let (ex, ez) = (rot * Vector3::x(), rot * Vector3::z());
        for (d, &th) in self.beam_dir_cell.iter_mut().zip(&self.theta_rad) {
            let v = (ex * th.sin() + ez * th.cos()) * inv_cell;
            *d = [v.x as f32, v.y as f32, v.z as f32];
        }
        let t = (pose.world_from_probe.translation.vector * inv_cell).map(|v| v as f32);
        let tex_scale = (self.cfg.speckle_cell_mm / self.cfg.texture_cell_mm) as f32;
        let speckle_seed = mix64(seed ^ 0x5BEC_C1E0_0000_0001);
        let texture_seed = mix64(seed ^ 0x7E87_0DE0_0000_0002);
        let (b_n, s_n) = (self.beams, self.samples);
        let dr_mm = self.dr_mm as f32;
        let dirs = &self.beam_dir_cell;
        // Coarse texture on every TEXTURE_ROW_STEP-th row (plus one past the end).
        let rows = self.texture.len() / b_n;
        let texture = crate::util::omp::SharedMut(self.texture.as_mut_ptr());
        crate::util::omp::parallel_for(rows, self.threads, &|ks| {
            for k in ks {
                let r = (k * TEXTURE_ROW_STEP) as f32 * dr_mm;
                // SAFETY: row k < rows of the texture buffer; each part writes its own rows.
                let row = unsafe { std::slice::from_raw_parts_mut(texture.get().add(k * b_n), b_n) };
                for (v, d) in row.iter_mut().zip(dirs) {
                    let p = [
                        (t.x + r * d[0]) * tex_scale,
                        (t.y + r * d[1]) * tex_scale,
                        (t.z + r * d[2]) * tex_scale,
                    ];
                    *v = smooth_value_noise(p, texture_seed);
                }
            }
        });
        let (lut, texture, labels, r_mm) = (&*self.lut, &self.texture, &self.labels, &self.r_mm);
        assert!(
            self.re.len() == s_n * b_n && self.im.len() == s_n * b_n,
            "polar field buffers"
        );
        let (re_all, im_all) = (
            crate::util::omp::SharedMut(self.re.as_mut_ptr()),
            crate::util::omp::SharedMut(self.im.as_mut_ptr()),
        );
        crate::util::omp::parallel_for(s_n, self.threads, &|samples| {
            for s in samples {
                let r = r_mm[s];
                let (k, frac) = (
                    s / TEXTURE_ROW_STEP,
                    (s % TEXTURE_ROW_STEP) as f32 / TEXTURE_ROW_STEP as f32,
                );
                let tex0 = &texture[k * b_n..(k + 1) * b_n];
                let tex1 = &texture[(k + 1) * b_n..(k + 2) * b_n];
                let labels = &labels[s * b_n..(s + 1) * b_n];
                // SAFETY: row s < s_n of the buffers checked above; each part writes its own rows.
                let (re, im) = unsafe {
                    (
                        std::slice::from_raw_parts_mut(re_all.get().add(s * b_n), b_n),
                        std::slice::from_raw_parts_mut(im_all.get().add(s * b_n), b_n),
                    )
                };
                for b in 0..b_n {
                    let c = labels[b] as usize;
                    let d = &dirs[b];
                    let (nr, ni) = complex_value_noise([t.x + r * d[0], t.y + r * d[1], t.z + r * d[2]], speckle_seed);
                    // exp(x) for |x| <= texture depth (a few dB): cubic Taylor, < 1 % off at 6 dB.
                    let x = lut.texture_np[c] * (tex0[b] + (tex1[b] - tex0[b]) * frac);
                    let a = lut.amp[c] * (1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0))));
                    re[b] = a * nr;
                    im[b] = a * ni;
                }
            }
        });
    }

    /// Specular boundary echoes: `gain * |r| * cos^n` at every sample where the impedance changes
    /// along the beam, `r` the amplitude reflection coefficient of the jump and `cos` that of the
    /// incidence angle between the beam and the boundary normal.
    ///
    /// The boundary direction comes from where the same boundary crosses the neighbouring beams
    /// `b - k` and `b + k` (the nearest impedance jump within [`SPECULAR_SEARCH_MM`]), over a lateral
    /// baseline of at least [`SPECULAR_BASELINE_MM`]: this follows the boundary across the voxel
    /// staircase of label volumes, where a local gradient would make grazing boundaries (lung
    /// edges along the beams) sparkle.
    fn add_specular(&mut self, gain: f32) {
        let b_n = self.beams;
        let s_n = self.samples;
        let z = &self.lut.z_mrayl;
        let labels = &self.labels;
        let zat = |i: usize| z[labels[i] as usize];
        let half_exp = (self.cfg.specular_exponent / 2.0) as f32;
        let dr = self.dr_mm as f32;
        let search = ((SPECULAR_SEARCH_MM / self.dr_mm).ceil() as usize).max(1);
        // Offset (samples) of the boundary crossing nearest to sample `s` on beam `bb`.
        let crossing = |bb: usize, s: usize| -> Option<isize> {
            (0..=search as isize).flat_map(|d| [d, -d]).find(|&d| {
                let ss = s as isize + d;
                ss >= 1 && (ss as usize) < s_n - 1 && {
                    let j = ss as usize * b_n + bb;
                    zat(j - b_n) != zat(j + b_n)
                }
            })
        };
        let miss = search as f32 + 1.0;
        for s in 1..s_n - 1 {
            let beam_mm = self.r_mm[s] * self.dtheta_rad as f32;
            let k = ((SPECULAR_BASELINE_MM as f32 / (2.0 * beam_mm)).ceil() as usize).clamp(1, MAX_SPECULAR_K);
            for b in 0..b_n {
                let i = s * b_n + b;
                let (z_up, z_dn) = (zat(i - b_n), zat(i + b_n));
                if z_up == z_dn {
                    continue;
                }
                let (bl, br) = (b.saturating_sub(k), (b + k).min(b_n - 1));
                let lateral_mm = (br - bl) as f32 * beam_mm;
                let depth_samples = match (crossing(bl, s), crossing(br, s)) {
                    (Some(l), Some(r)) => (r - l).unsigned_abs() as f32,
                    (Some(o), None) | (None, Some(o)) => o.unsigned_abs() as f32 + miss,
                    (None, None) => 2.0 * miss,
                };
                let depth_mm = depth_samples * dr;
                let cos2 = lateral_mm * lateral_mm / (lateral_mm * lateral_mm + depth_mm * depth_mm);
                let refl = (z_dn - z_up).abs() / (z_up + z_dn);
                self.re[i] += gain * refl * cos2.powf(half_exp);
            }
        }
    }

    /// Attenuation and transmission loss along each beam; dropout; receiver noise and clutter.
    fn propagate(&mut self, art: &Artifacts, seed: u64) {
        let b_n = self.beams;
        self.beam_acc_db.fill(0.0);
        self.beam_dropout_db.fill(0.0);
        if art.dropout > 0.0 {
            let d = &self.cfg.artifacts.dropout;
            let s = art.dropout as f64;
            let width = d.width_deg.to_radians() * (0.5 + 0.5 * s);
            let half = self.geom.half_angle_rad();
            let (left, right) = match art.dropout_side {
                DropoutSide::Left => (true, false),
                DropoutSide::Right => (false, true),
                _ => (true, true),
            };
            for (loss, &th) in self.beam_dropout_db.iter_mut().zip(&self.theta_rad) {
                if (th < 0.0 && left) || (th > 0.0 && right) {
                    // Full loss over the outer 60 % of the band, a smooth ramp over the inner 40 %.
                    let u = ((th.abs() - (half - width)) / (0.4 * width)).clamp(0.0, 1.0);
                    *loss = (s * d.max_loss_db * u * u * (3.0 - 2.0 * u)) as f32;
                }
            }
            let patch_seed = mix64(seed ^ 0xD40F_0000_0000_0003);
            for (p, &r) in self.row_patch.iter_mut().zip(&self.r_mm) {
                *p = 0.35 + 0.65 * (0.5 + 0.5 * smooth_noise_1d(r / d.patch_mm as f32, patch_seed));
            }
        }
        let floor_amp = 10f32.powf(self.cfg.noise_floor_db as f32 / 20.0);
        let clutter_amp = if art.clutter > 0.0 {
            art.clutter * 10f32.powf(self.cfg.artifacts.clutter.level_db as f32 / 20.0)
        } else {
            0.0
        };
        let clutter_decay = 1.0 / self.cfg.artifacts.clutter.decay_mm as f32;
        let noise_seed = mix64(seed ^ 0x0E1E_C000_0000_0004);
        let clutter_seed = mix64(seed ^ 0xC100_0000_0000_0005);
        let lut = &*self.lut;
        for s in 0..self.samples {
            let row = s * b_n;
            let patch = self.row_patch[s];
            let clutter = clutter_amp * (-self.r_mm[s] * clutter_decay).exp();
            for b in 0..b_n {
                let i = row + b;
                let c = self.labels[i] as usize;
                let mut acc = self.beam_acc_db[b] + lut.att_db_per_sample[c];
                if s > 0 {
                    let p = self.labels[i - b_n] as usize;
                    if p != c {
                        let (z1, z2) = (lut.z_mrayl[p], lut.z_mrayl[c]);
                        let r = (z2 - z1) / (z2 + z1);
                        acc -= 20.0 * (1.0 - r * r).max(1e-6).log10();
                    }
                }
                self.beam_acc_db[b] = acc;
                let loss_db = (acc + self.beam_dropout_db[b] * patch).min(300.0);
                let k = (-loss_db * DB_TO_NP).exp();
                let (nr, ni) = complex_white(i as u64, noise_seed);
                let mut re = self.re[i] * k + floor_amp * nr;
                let mut im = self.im[i] * k + floor_amp * ni;
                if clutter > 0.0 {
                    let (cr, ci) = complex_white(i as u64, clutter_seed);
                    re += clutter * cr;
                    im += clutter * ci;
                }
                self.re[i] = re;
                self.im[i] = im;
            }
        }
    }

    /// Separable PSF on the complex field: axial (re/im -> tmp), then lateral (tmp -> re/im).
    fn point_spread(&mut self) {
        let b_n = self.beams;
        let s_n = self.samples;
        let ka = self.axial_kernel.len() / 2;
        self.tmp_re.fill(0.0);
        self.tmp_im.fill(0.0);
        for s in 0..s_n {
            let (dst_re, dst_im) = (
                &mut self.tmp_re[s * b_n..(s + 1) * b_n],
                &mut self.tmp_im[s * b_n..(s + 1) * b_n],
            );
            for (k, &w) in self.axial_kernel.iter().enumerate() {
                let Some(src) = (s + k).checked_sub(ka).filter(|&v| v < s_n) else {
                    continue;
                };
                axpy(dst_re, &self.re[src * b_n..(src + 1) * b_n], w);
                axpy(dst_im, &self.im[src * b_n..(src + 1) * b_n], w);
            }
        }
        self.re.fill(0.0);
        self.im.fill(0.0);
        for s in 0..s_n {
            let (off, radius) = self.lateral_spans[s];
            let kernel = &self.lateral_kernels[off..off + 2 * radius + 1];
            let range = s * b_n..(s + 1) * b_n;
            let (src_re, src_im) = (&self.tmp_re[range.clone()], &self.tmp_im[range.clone()]);
            let (dst_re, dst_im) = (&mut self.re[range.clone()], &mut self.im[range]);
            for (k, &w) in kernel.iter().enumerate() {
                // dst[b] += w * src[b + k - radius] over the beams where both exist.
                if k >= radius {
                    let sh = k - radius;
                    axpy(&mut dst_re[..b_n - sh], &src_re[sh..], w);
                    axpy(&mut dst_im[..b_n - sh], &src_im[sh..], w);
                } else {
                    let sh = radius - k;
                    axpy(&mut dst_re[sh..], &src_re[..b_n - sh], w);
                    axpy(&mut dst_im[sh..], &src_im[..b_n - sh], w);
                }
            }
        }
    }

    /// Envelope intensity (lightly smoothed along depth, `[1, 2, 1] / 4`, like a scanner's video
    /// filter: it fills the deepest speckle nulls), TGC, gain and log compression into `tmp_re` as
    /// display levels in [0, 255].
    fn compress(&mut self, extra_gain_db: f32) {
        let b_n = self.beams;
        let s_n = self.samples;
        let dr = self.cfg.dynamic_range_db as f32;
        let lo_db = self.cfg.white_db as f32 - dr;
        let scale = 255.0 / dr;
        // 10 log10(x) = (10 log10 2) log2(x)
        const TEN_LOG10_2: f32 = 3.010_3;
        for ((e, &a), &b) in self.tmp_im.iter_mut().zip(&self.re).zip(&self.im) {
            *e = a * a + b * b;
        }
        for s in 0..s_n {
            let offset = self.tgc_db[s] + self.cfg.gain_db as f32 + extra_gain_db - lo_db;
            let (up, dn) = (s.saturating_sub(1), (s + 1).min(s_n - 1));
            let e = &self.tmp_im;
            let (e_up, e_mid, e_dn) = (
                &e[up * b_n..(up + 1) * b_n],
                &e[s * b_n..(s + 1) * b_n],
                &e[dn * b_n..(dn + 1) * b_n],
            );
            for (((d, &u), &m), &n) in self.tmp_re[s * b_n..(s + 1) * b_n]
                .iter_mut()
                .zip(e_up)
                .zip(e_mid)
                .zip(e_dn)
            {
                let db = TEN_LOG10_2 * (0.25 * (u + n) + 0.5 * m + 1e-30).log2() + offset;
                *d = (db * scale).clamp(0.0, 255.0);
            }
        }
    }

    /// Bilinear scan conversion of the display levels into the sector.
    fn scan_convert(&self, out: &mut [u8]) {
        out.fill(0);
        let d = &self.tmp_re;
        let b_n = self.beams;
        for t in &self.scan {
            let i = t.src as usize;
            let top = d[i] + (d[i + 1] - d[i]) * t.w_b;
            let bot = d[i + b_n] + (d[i + b_n + 1] - d[i + b_n]) * t.w_b;
            out[t.dst as usize] = (top + (bot - top) * t.w_s + 0.5) as u8;
        }
    }
}

#[cfg(test)]
mod tests;
