//! NIfTI-1 label volumes (MM-WHS 2017 `*_label.nii.gz`, generated phantoms): load a `.nii` /
//! `.nii.gz` file into a [`LabelVolume`] and save one back.
//!
//! **World frame.** A NIfTI sform/qform maps voxels to the scanner's RAS+ world (+x right,
//! +y anterior, +z superior). Everything inside usview is LPS (spec §2: +x patient left,
//! +y posterior, +z superior), so the loader negates the x and y rows of the file's affine,
//! `world_from_voxel = diag(-1, -1, 1, 1) * ras_from_voxel`, and [`save_label_nifti`] undoes it.
//! A saved phantom loads back in the frame it was generated in, and a real MM-WHS volume lands
//! in LPS patient coordinates, as DICOM or ITK would give them.
//!
//! **Affine** (the NIfTI "best" transform, as nifti1_io and nibabel choose it): the sform when
//! `sform_code > 0`, else the qform (quaternion, `qfac = pixdim[0]`) when `qform_code > 0`, else
//! NIfTI method 1 (`diag(pixdim[1..=3])`, voxel 0 at the origin). The voxel data is never
//! reordered: flipped, permuted or oblique axes are carried by the affine alone. Spatial units
//! of metres or micrometres (`xyzt_units`) are converted to millimetres.
//!
//! **Labels.** Voxels may be stored as any integer type, float32 or float64 (`scl_slope` /
//! `scl_inter` applied when set); float values must be integral within `LABEL_ROUND_TOL` and
//! are rounded. File values map to compact codes with [`code::from_file_label`] (MM-WHS codes,
//! the valve codes 421/551, phantom tissue codes 1020-1025); unknown values become background
//! and are counted in the [`NiftiLoadReport`]. A volume with none of LV, RV, LA, RA is an error.
//! After loading, the valves are derived (`valves::derive_valves`, spec §1) unless
//! [`LoadOptions::derive_valves`] is off.
//!
//! **Saving** writes int16 labels in MM-WHS codes ([`code::to_mmwhs`]) with the affine as sform
//! (code 2, aligned) and, when it is a rotation times a scaling, also as qform (code 2);
//! `.nii.gz` (gzip without timestamp) or `.nii` by extension; atomically (temporary file, then
//! rename). Identical volumes give byte-identical files.
//!
//! Nothing here panics on file contents: every problem is a one-line [`NiftiLoadError`].

use super::label_volume::VolumeError;
use super::{valves, LabelVolume};
use crate::anatomy::code;
use anyhow::{bail, ensure, Context};
use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};
use nifti::{DataElement, InMemNiftiVolume, NiftiError, NiftiHeader, NiftiType};
use std::collections::BTreeMap;
use std::fmt;
use std::fs::File;
use std::io::{self, BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

/// Largest distance of a float label value from the nearest integer that is still rounded
/// (float noise of resampling pipelines); anything farther is an interpolated, unusable label.
pub(crate) const LABEL_ROUND_TOL: f64 = 1e-3;

/// Size of a NIfTI-1 header in bytes.
const HEADER_LEN: usize = 348;
/// Header plus the 4-byte extender: where the voxels of a `.nii` without extensions start.
const DATA_OFFSET: usize = 352;
/// Relative determinant below which the affine is called singular (columns nearly parallel).
const SINGULAR_REL_DET: f64 = 1e-6;

/// How [`load_label_nifti_with`] post-processes the labels.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadOptions {
    /// Half width of the valve bands in mm (spec §1, default 2.5).
    pub valve_half_width_mm: f64,
    /// Derive MV / TV after loading (default true). Off: the labels exactly as in the file.
    pub derive_valves: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            valve_half_width_mm: 2.5,
            derive_valves: true,
        }
    }
}

/// Which header fields gave the voxel-to-world affine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AffineSource {
    /// `srow_x/y/z`, with the file's `sform_code`.
    Sform(i16),
    /// The quaternion, offsets and `pixdim`, with the file's `qform_code`.
    Qform(i16),
    /// Neither code set: NIfTI method 1, `diag(pixdim[1..=3])`.
    Pixdim,
}

impl fmt::Display for AffineSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            AffineSource::Sform(c) => write!(f, "sform (code {c})"),
            AffineSource::Qform(c) => write!(f, "qform (code {c})"),
            AffineSource::Pixdim => f.write_str("pixdim scaling (no sform/qform)"),
        }
    }
}

/// What the loader found besides the volume itself.
#[derive(Clone, Debug, PartialEq)]
pub struct NiftiLoadReport {
    /// Voxel storage type of the file.
    pub datatype: NiftiType,
    /// Where the affine came from.
    pub affine_source: AffineSource,
    /// `(scl_slope, scl_inter)` when the file asked for scaling.
    pub scaling: Option<(f64, f64)>,
    /// Millimetres per file unit (1 for mm or unknown, 1000 for metres, 0.001 for micrometres).
    pub mm_per_unit: f64,
    /// Label values usview does not know, with their voxel counts (mapped to background),
    /// ascending by value.
    pub unknown_labels: Vec<(i64, usize)>,
    /// `(MV, TV)` voxels painted by the valve derivation (None when it was off).
    pub valves: Option<(usize, usize)>,
}

impl NiftiLoadReport {
    /// Total number of voxels whose value was unknown.
    pub fn unknown_voxels(&self) -> usize {
        self.unknown_labels.iter().map(|&(_, n)| n).sum()
    }
}

/// Why a NIfTI label file could not be loaded. Every message is one line naming the file.
#[derive(Debug, thiserror::Error)]
pub enum NiftiLoadError {
    #[error("{}: cannot open: {source}", .path.display())]
    Open { path: PathBuf, source: io::Error },
    #[error("{}: not a NIfTI-1 file: {reason}", .path.display())]
    NotNifti { path: PathBuf, reason: String },
    #[error("{}: unreadable gzip stream: {reason}", .path.display())]
    Gzip { path: PathBuf, reason: String },
    #[error("{}: truncated NIfTI file: {got} of {expected} voxel data bytes", .path.display())]
    Truncated { path: PathBuf, got: usize, expected: usize },
    #[error("{}: cannot read the NIfTI voxel data: {reason}", .path.display())]
    Read { path: PathBuf, reason: String },
    #[error("{}: bitpix is {bitpix}, but datatype {datatype} has {expected} bits per voxel (damaged header)", .path.display())]
    BadBitpix {
        path: PathBuf,
        bitpix: i16,
        datatype: String,
        expected: usize,
    },
    #[error("{}: scl_inter is {inter} with scl_slope {slope}: the voxel scaling is not finite", .path.display())]
    BadScaling { path: PathBuf, slope: f32, inter: f32 },
    #[error("{}: invalid NIfTI dimensions dim = {dim:?}", .path.display())]
    BadDims { path: PathBuf, dim: [u16; 8] },
    #[error(
        "{}: {ndim}-D image (dim = {dim:?}); only a single 3-D label volume is supported",
        .path.display()
    )]
    TooManyDims { path: PathBuf, ndim: u16, dim: [u16; 8] },
    #[error(
        "{}: unsupported datatype {name} (code {code}); labels must be integers, float32 or float64",
        .path.display()
    )]
    UnsupportedDatatype { path: PathBuf, code: i16, name: String },
    #[error("{}: zero or non-finite voxel spacing {spacing:?} mm in the {source_kind}", .path.display())]
    BadSpacing {
        path: PathBuf,
        source_kind: AffineSource,
        spacing: [f64; 3],
    },
    #[error("{}: non-finite entries in the {source_kind}", .path.display())]
    NonFiniteAffine { path: PathBuf, source_kind: AffineSource },
    #[error(
        "{}: singular voxel-to-world affine from the {source_kind} (relative determinant {rel_det:.2e})",
        .path.display()
    )]
    SingularAffine {
        path: PathBuf,
        source_kind: AffineSource,
        rel_det: f64,
    },
    #[error(
        "{}: non-integral label value {value} at voxel {voxel:?} (label maps must not be interpolated)",
        .path.display()
    )]
    NonIntegralLabel {
        path: PathBuf,
        value: f64,
        voxel: [usize; 3],
    },
    #[error(
        "{}: no known cardiac label (LV 500, RV 600, LA 420, RA 550); values found: {found}",
        .path.display()
    )]
    NoKnownLabels { path: PathBuf, found: String },
    #[error("{}: valve half width must be finite and >= 0 mm, got {width}", .path.display())]
    BadValveWidth { path: PathBuf, width: f64 },
    #[error("{}: {source}", .path.display())]
    Volume { path: PathBuf, source: VolumeError },
}

/// Load a NIfTI label volume with the default [`LoadOptions`] (valves derived, 2.5 mm).
pub fn load_label_nifti(path: &Path) -> Result<LabelVolume, NiftiLoadError> {
    load_label_nifti_with(path, &LoadOptions::default())
}

/// Load a NIfTI label volume with explicit options.
pub fn load_label_nifti_with(path: &Path, opts: &LoadOptions) -> Result<LabelVolume, NiftiLoadError> {
    load_label_nifti_report(path, opts).map(|(vol, _)| vol)
}

/// Load a NIfTI label volume and report what was found (unknown labels, affine source, ...).
pub fn load_label_nifti_report(
    path: &Path,
    opts: &LoadOptions,
) -> Result<(LabelVolume, NiftiLoadReport), NiftiLoadError> {
    let p = || path.to_path_buf();
    let w = opts.valve_half_width_mm;
    if opts.derive_valves && !(w.is_finite() && w >= 0.0) {
        return Err(NiftiLoadError::BadValveWidth { path: p(), width: w });
    }
    let (header, mut reader, gz) = open_header(path)?;
    let dims = check_dims(path, &header)?;
    let datatype = check_datatype(path, &header)?;
    let bits = datatype.size_of() * 8;
    if header.bitpix as i64 != bits as i64 {
        return Err(NiftiLoadError::BadBitpix {
            path: p(),
            bitpix: header.bitpix,
            datatype: format!("{datatype:?}").to_lowercase(),
            expected: bits,
        });
    }
    let scaling = scaling(&header);
    if scaling.is_some() && header.scl_inter.is_infinite() {
        return Err(NiftiLoadError::BadScaling {
            path: p(),
            slope: header.scl_slope,
            inter: header.scl_inter,
        });
    }
    let (ras_from_voxel, affine_source, mm_per_unit) = header_affine(path, &header)?;
    let world_from_voxel = flip_ras_lps(&ras_from_voxel);

    // Skip the extensions (and any padding) up to vox_offset; the crate would read data from
    // byte 352 when the extender says "no extensions" even if vox_offset is larger.
    let vox_offset = header.vox_offset;
    let offset = if vox_offset.is_finite() && vox_offset >= DATA_OFFSET as f32 {
        vox_offset as u64
    } else {
        DATA_OFFSET as u64
    };
    let skip = offset - HEADER_LEN as u64;
    let skipped = io::copy(&mut (&mut reader).take(skip), &mut io::sink()).map_err(|e| stream_error(path, gz, &e))?;
    if skipped < skip {
        return Err(NiftiLoadError::Truncated {
            path: p(),
            got: 0,
            expected: voxel_bytes(&header, datatype),
        });
    }
    let volume = InMemNiftiVolume::from_reader(&mut reader, &header).map_err(|e| match e {
        NiftiError::IncompatibleLength(got, expected) => NiftiLoadError::Truncated {
            path: p(),
            got,
            expected,
        },
        NiftiError::Io(e) => stream_error(path, gz, &e),
        e => NiftiLoadError::Read {
            path: p(),
            reason: one_line(&e.to_string()),
        },
    })?;
    if gz {
        // A gzip stream is only known to be intact once its trailer (CRC) has been checked.
        io::copy(&mut reader, &mut io::sink()).map_err(|e| stream_error(path, gz, &e))?;
    }

    let mut mapper = LabelMapper::new(dims);
    let data = decode_labels(path, volume, datatype, scaling, &mut mapper)?;
    let cardiac = [code::LV, code::RV, code::LA, code::RA];
    if !data.iter().any(|c| cardiac.contains(c)) {
        return Err(NiftiLoadError::NoKnownLabels {
            path: p(),
            found: mapper.describe_found(&data),
        });
    }
    let mut vol = LabelVolume::new(dims, data, world_from_voxel)
        .map_err(|source| NiftiLoadError::Volume { path: p(), source })?;
    let valves = opts.derive_valves.then(|| valves::derive_valves(&mut vol, w));
    let report = NiftiLoadReport {
        datatype,
        affine_source,
        scaling,
        mm_per_unit,
        unknown_labels: mapper.unknown.into_iter().collect(),
        valves,
    };
    Ok((vol, report))
}

/// `diag(-1, -1, 1, 1) * m`: converts a voxel-to-world affine between the NIfTI RAS+ world and
/// usview's LPS world (the map is its own inverse).
pub fn flip_ras_lps(m: &Matrix4<f64>) -> Matrix4<f64> {
    let mut out = *m;
    for c in 0..4 {
        out[(0, c)] = -out[(0, c)];
        out[(1, c)] = -out[(1, c)];
    }
    out
}

/// Save `vol` as int16 MM-WHS label codes with its affine (LPS converted back to NIfTI RAS+) as
/// sform; gzip-compressed when `path` ends in `.nii.gz`, plain for `.nii`. Written atomically;
/// identical volumes give byte-identical files.
pub fn save_label_nifti(vol: &LabelVolume, path: &Path) -> anyhow::Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let gz = if name.ends_with(".nii.gz") {
        true
    } else if name.ends_with(".nii") {
        false
    } else {
        bail!(
            "{}: a NIfTI output file name must end in .nii or .nii.gz",
            path.display()
        );
    };
    let bytes = encode_label_nifti(vol, gz).with_context(|| format!("encoding {}", path.display()))?;
    crate::util::write_atomic(path, &bytes)
}

// ---------------------------------------------------------------------------------------------
// Reading

/// Open `path` (gzip detected from the content, not the name) and parse its NIfTI-1 header.
fn open_header(path: &Path) -> Result<(NiftiHeader, Box<dyn Read>, bool), NiftiLoadError> {
    let p = || path.to_path_buf();
    let file = File::open(path).map_err(|source| NiftiLoadError::Open { path: p(), source })?;
    let mut buffered = BufReader::new(file);
    let head = buffered
        .fill_buf()
        .map_err(|source| NiftiLoadError::Open { path: p(), source })?;
    if head.is_empty() {
        return Err(NiftiLoadError::NotNifti {
            path: p(),
            reason: "the file is empty".into(),
        });
    }
    let gz = head.starts_with(&[0x1f, 0x8b]);
    let mut reader: Box<dyn Read> = if gz {
        Box::new(flate2::bufread::MultiGzDecoder::new(buffered))
    } else {
        Box::new(buffered)
    };
    let mut raw = [0u8; HEADER_LEN];
    if let Err(e) = reader.read_exact(&mut raw) {
        return Err(if e.kind() == io::ErrorKind::UnexpectedEof {
            let what = if gz { "the decompressed data is" } else { "the file is" };
            NiftiLoadError::NotNifti {
                path: p(),
                reason: format!("{what} shorter than a {HEADER_LEN}-byte header"),
            }
        } else {
            stream_error(path, gz, &e)
        });
    }
    let size_le = i32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]]);
    let size_be = i32::from_be_bytes([raw[0], raw[1], raw[2], raw[3]]);
    if size_le == 540 || size_be == 540 {
        let reason = "NIfTI-2 header (sizeof_hdr 540) is not supported; convert to NIfTI-1".into();
        return Err(NiftiLoadError::NotNifti { path: p(), reason });
    }
    if size_le != HEADER_LEN as i32 && size_be != HEADER_LEN as i32 {
        let reason = format!("sizeof_hdr is {size_le}, expected {HEADER_LEN}");
        return Err(NiftiLoadError::NotNifti { path: p(), reason });
    }
    let magic = &raw[344..348];
    if magic == b"ni1\0" {
        let reason = "header-only NIfTI (.hdr/.img pair) is not supported; convert to .nii or .nii.gz".into();
        return Err(NiftiLoadError::NotNifti { path: p(), reason });
    }
    if magic != b"n+1\0" {
        let reason = format!("bad magic {:?}, expected \"n+1\"", String::from_utf8_lossy(magic));
        return Err(NiftiLoadError::NotNifti { path: p(), reason });
    }
    let header = NiftiHeader::from_reader(&raw[..]).map_err(|e| NiftiLoadError::NotNifti {
        path: p(),
        reason: one_line(&e.to_string()),
    })?;
    Ok((header, reader, gz))
}

/// Map an I/O error while streaming the file: gzip problems get their own message.
fn stream_error(path: &Path, gz: bool, e: &io::Error) -> NiftiLoadError {
    let reason = one_line(&e.to_string());
    if gz {
        NiftiLoadError::Gzip {
            path: path.to_path_buf(),
            reason,
        }
    } else {
        NiftiLoadError::Read {
            path: path.to_path_buf(),
            reason,
        }
    }
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// `[nx, ny, nz]` of a single 3-D volume (missing axes of 1-D/2-D images count 1).
fn check_dims(path: &Path, h: &NiftiHeader) -> Result<[usize; 3], NiftiLoadError> {
    let dim = h.dim;
    let nd = dim[0];
    // NIfTI stores dims as int16: values above i16::MAX are negative in the file.
    if nd == 0 || nd > 7 || dim[1..=nd as usize].iter().any(|&d| d == 0 || d > i16::MAX as u16) {
        return Err(NiftiLoadError::BadDims {
            path: path.to_path_buf(),
            dim,
        });
    }
    if nd > 3 && dim[4..=nd as usize].iter().any(|&d| d > 1) {
        return Err(NiftiLoadError::TooManyDims {
            path: path.to_path_buf(),
            ndim: nd,
            dim,
        });
    }
    Ok([1, 2, 3].map(|a| if a <= nd as usize { dim[a] as usize } else { 1 }))
}

fn check_datatype(path: &Path, h: &NiftiHeader) -> Result<NiftiType, NiftiLoadError> {
    use NiftiType::*;
    let unsupported = |name: String| NiftiLoadError::UnsupportedDatatype {
        path: path.to_path_buf(),
        code: h.datatype,
        name,
    };
    let t = h.data_type().map_err(|_| unsupported("unknown".into()))?;
    match t {
        Uint8 | Int8 | Uint16 | Int16 | Uint32 | Int32 | Uint64 | Int64 | Float32 | Float64 => Ok(t),
        other => Err(unsupported(format!("{other:?}").to_lowercase())),
    }
}

fn voxel_bytes(h: &NiftiHeader, t: NiftiType) -> usize {
    let n: usize = h.dim[1..=(h.dim[0].clamp(1, 7) as usize)]
        .iter()
        .map(|&d| d as usize)
        .product();
    n.saturating_mul(t.size_of())
}

/// `(slope, inter)` when the header asks for scaling (slope finite, non-zero and not the
/// identity); a NaN inter counts as 0, as in nibabel (an infinite one is refused by the loader).
fn scaling(h: &NiftiHeader) -> Option<(f64, f64)> {
    let slope = h.scl_slope as f64;
    let inter = if h.scl_inter.is_nan() { 0.0 } else { h.scl_inter as f64 };
    (slope.is_finite() && slope != 0.0 && !(slope == 1.0 && inter == 0.0)).then_some((slope, inter))
}

/// The file's voxel-to-RAS affine in millimetres, where it came from, and mm per file unit.
fn header_affine(path: &Path, h: &NiftiHeader) -> Result<(Matrix4<f64>, AffineSource, f64), NiftiLoadError> {
    let p = || path.to_path_buf();
    let nd = h.dim[0] as usize;
    // pixdim of an axis the image does not have (1-D/2-D) may be anything: use 1.
    let pix = |a: usize| {
        let v = h.pixdim[a] as f64;
        if a > nd && !(v.is_finite() && v != 0.0) {
            1.0
        } else {
            v
        }
    };
    let (mut m, source) = if h.sform_code > 0 {
        let r = [h.srow_x, h.srow_y, h.srow_z];
        let mut m = Matrix4::identity();
        for (i, row) in r.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                m[(i, j)] = v as f64;
            }
        }
        (m, AffineSource::Sform(h.sform_code))
    } else if h.qform_code > 0 {
        let source = AffineSource::Qform(h.qform_code);
        // nifti1_io's convention: a non-positive pixdim[0] means qfac = -1, else +1; negative
        // pixdim[1..=3] are taken by magnitude (nibabel refuses them, nifti1_io uses 1).
        let spacing = [pix(1).abs(), pix(2).abs(), pix(3).abs()];
        if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(NiftiLoadError::BadSpacing {
                path: p(),
                source_kind: source,
                spacing,
            });
        }
        let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let bcd = [h.quatern_b, h.quatern_c, h.quatern_d].map(|v| v as f64);
        let offset = [h.quatern_x, h.quatern_y, h.quatern_z].map(|v| v as f64);
        if bcd.iter().chain(&offset).any(|v| !v.is_finite()) {
            return Err(NiftiLoadError::NonFiniteAffine {
                path: p(),
                source_kind: source,
            });
        }
        let r = quaternion_rotation(bcd);
        let lin = r * Matrix3::from_diagonal(&Vector3::new(spacing[0], spacing[1], qfac * spacing[2]));
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin);
        for (i, o) in offset.iter().enumerate() {
            m[(i, 3)] = *o;
        }
        (m, source)
    } else {
        // negative pixdim are taken by magnitude, as nibabel does: a sign here is no
        // orientation (there is no transform to carry one), so it must not mirror the volume
        let mut m = Matrix4::identity();
        for a in 0..3 {
            m[(a, a)] = pix(a + 1).abs();
        }
        (m, AffineSource::Pixdim)
    };
    let lin = m.fixed_view::<3, 3>(0, 0).into_owned();
    let spacing = [0, 1, 2].map(|c| lin.column(c).norm());
    if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(NiftiLoadError::BadSpacing {
            path: p(),
            source_kind: source,
            spacing,
        });
    }
    if m.iter().any(|v| !v.is_finite()) {
        return Err(NiftiLoadError::NonFiniteAffine {
            path: p(),
            source_kind: source,
        });
    }
    let rel_det = lin.determinant() / (spacing[0] * spacing[1] * spacing[2]);
    if rel_det.abs() < SINGULAR_REL_DET {
        return Err(NiftiLoadError::SingularAffine {
            path: p(),
            source_kind: source,
            rel_det,
        });
    }
    // xyzt_units & 7: 1 metre, 2 millimetre, 3 micrometre, 0 unknown (taken as mm).
    let mm_per_unit = match h.xyzt_units & 0o7 {
        1 => 1000.0,
        3 => 0.001,
        _ => 1.0,
    };
    if mm_per_unit != 1.0 {
        for i in 0..3 {
            for j in 0..4 {
                m[(i, j)] *= mm_per_unit;
            }
        }
    }
    Ok((m, source, mm_per_unit))
}

/// Rotation of the NIfTI quaternion `(b, c, d)` with `a = sqrt(1 - b² - c² - d²)`, following
/// nifti1_io (`a` nearly 0: a 180-degree rotation, `(b, c, d)` renormalised).
fn quaternion_rotation([b, c, d]: [f64; 3]) -> Matrix3<f64> {
    let s = b * b + c * c + d * d;
    let (a, b, c, d) = if 1.0 - s < 1e-7 {
        let n = s.sqrt();
        (0.0, b / n, c / n, d / n)
    } else {
        ((1.0 - s).sqrt(), b, c, d)
    };
    #[rustfmt::skip]
    let r = Matrix3::new(
        a * a + b * b - c * c - d * d, 2.0 * (b * c - a * d),         2.0 * (b * d + a * c),
        2.0 * (b * c + a * d),         a * a + c * c - b * b - d * d, 2.0 * (c * d - a * b),
        2.0 * (b * d - a * c),         2.0 * (c * d + a * b),         a * a + d * d - c * c - b * b,
    );
    r
}

/// File label values to compact codes, counting the values it does not know.
struct LabelMapper {
    /// `from_file_label` for every value it knows (they all lie in 0..=1025).
    lut: Vec<Option<u8>>,
    unknown: BTreeMap<i64, usize>,
    dims: [usize; 3],
}

impl LabelMapper {
    fn new(dims: [usize; 3]) -> Self {
        let lut = (0..=1025).map(code::from_file_label).collect();
        Self {
            lut,
            unknown: BTreeMap::new(),
            dims,
        }
    }

    #[inline]
    fn map(&mut self, v: i64) -> u8 {
        if let Some(&Some(c)) = usize::try_from(v).ok().and_then(|i| self.lut.get(i)) {
            return c;
        }
        *self.unknown.entry(v).or_default() += 1;
        code::BACKGROUND
    }

    fn voxel(&self, idx: usize) -> [usize; 3] {
        let [nx, ny, _] = self.dims;
        [idx % nx, (idx / nx) % ny, idx / (nx * ny)]
    }

    /// "205: 9 voxels, 7: 4 voxels" over known codes present and unknown values, for errors.
    fn describe_found(&self, data: &[u8]) -> String {
        let mut counts = [0usize; 256];
        for &c in data {
            counts[c as usize] += 1;
        }
        let mut found: Vec<(i64, usize)> = (1..256)
            .filter(|&c| counts[c] > 0)
            .map(|c| (code::to_mmwhs(c as u8) as i64, counts[c]))
            .chain(self.unknown.iter().map(|(&v, &n)| (v, n)))
            .collect();
        if found.is_empty() {
            return "only background (0)".into();
        }
        found.sort_unstable();
        const SHOWN: usize = 8;
        let mut s: Vec<String> = found
            .iter()
            .take(SHOWN)
            .map(|(v, n)| format!("{v}: {n} voxel{}", if *n == 1 { "" } else { "s" }))
            .collect();
        if found.len() > SHOWN {
            s.push(format!("... ({} more values)", found.len() - SHOWN));
        }
        s.join(", ")
    }
}

/// One stored voxel type: integers convert exactly, floats go through the rounding check.
trait Voxel: DataElement {
    fn integer(self) -> Option<i64>;
    fn real(self) -> f64;
}

macro_rules! int_voxel {
    ($($t:ty),*) => {$(
        impl Voxel for $t {
            #[inline]
            fn integer(self) -> Option<i64> {
                i64::try_from(self).ok()
            }
            #[inline]
            fn real(self) -> f64 {
                self as f64
            }
        }
    )*};
}
int_voxel!(u8, i8, u16, i16, u32, i32, u64, i64);

impl Voxel for f32 {
    fn integer(self) -> Option<i64> {
        None
    }
    fn real(self) -> f64 {
        self as f64
    }
}

impl Voxel for f64 {
    fn integer(self) -> Option<i64> {
        None
    }
    fn real(self) -> f64 {
        self
    }
}

fn decode_labels(
    path: &Path,
    volume: InMemNiftiVolume,
    t: NiftiType,
    scaling: Option<(f64, f64)>,
    mapper: &mut LabelMapper,
) -> Result<Vec<u8>, NiftiLoadError> {
    use NiftiType::*;
    match t {
        Uint8 => map_typed::<u8>(path, volume, scaling, mapper),
        Int8 => map_typed::<i8>(path, volume, scaling, mapper),
        Uint16 => map_typed::<u16>(path, volume, scaling, mapper),
        Int16 => map_typed::<i16>(path, volume, scaling, mapper),
        Uint32 => map_typed::<u32>(path, volume, scaling, mapper),
        Int32 => map_typed::<i32>(path, volume, scaling, mapper),
        Uint64 => map_typed::<u64>(path, volume, scaling, mapper),
        Int64 => map_typed::<i64>(path, volume, scaling, mapper),
        Float32 => map_typed::<f32>(path, volume, scaling, mapper),
        Float64 => map_typed::<f64>(path, volume, scaling, mapper),
        other => Err(NiftiLoadError::UnsupportedDatatype {
            path: path.to_path_buf(),
            code: other as i16,
            name: format!("{other:?}").to_lowercase(),
        }),
    }
}

fn map_typed<T: Voxel>(
    path: &Path,
    volume: InMemNiftiVolume,
    scaling: Option<(f64, f64)>,
    mapper: &mut LabelMapper,
) -> Result<Vec<u8>, NiftiLoadError> {
    let values: Vec<T> = volume.into_nifti_typed_data::<T>().map_err(|e| NiftiLoadError::Read {
        path: path.to_path_buf(),
        reason: one_line(&e.to_string()),
    })?;
    let mut out = Vec::with_capacity(values.len());
    for (idx, v) in values.into_iter().enumerate() {
        let label = match (scaling, v.integer()) {
            (None, Some(i)) => i,
            _ => {
                let (slope, inter) = scaling.unwrap_or((1.0, 0.0));
                let x = v.real() * slope + inter;
                let r = x.round();
                if !x.is_finite() || (x - r).abs() > LABEL_ROUND_TOL {
                    let voxel = mapper.voxel(idx);
                    return Err(NiftiLoadError::NonIntegralLabel {
                        path: path.to_path_buf(),
                        value: x,
                        voxel,
                    });
                }
                r as i64 // saturating: huge values are simply unknown
            }
        };
        out.push(mapper.map(label));
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Writing

/// The complete file: header, empty extender, int16 voxels (little endian), gzip when `gz`.
fn encode_label_nifti(vol: &LabelVolume, gz: bool) -> anyhow::Result<Vec<u8>> {
    let header = label_header(vol)?;
    let n = vol.data.len();
    let mut bytes = Vec::with_capacity(DATA_OFFSET + 2 * n);
    write_header_le(&header, &mut bytes);
    bytes.extend_from_slice(&[0u8; 4]);
    for &c in &vol.data {
        bytes.extend_from_slice(&(code::to_mmwhs(c) as i16).to_le_bytes());
    }
    if !gz {
        return Ok(bytes);
    }
    // mtime 0, no file name, OS "unknown": nothing in the output depends on time or place.
    let mut enc = flate2::GzBuilder::new()
        .mtime(0)
        .operating_system(255)
        .write(Vec::with_capacity(bytes.len() / 8 + 64), flate2::Compression::new(6));
    enc.write_all(&bytes)?;
    Ok(enc.finish()?)
}

/// The NIfTI-1 header of a saved label volume (int16, mm, sform code 2, qform when rigid).
fn label_header(vol: &LabelVolume) -> anyhow::Result<NiftiHeader> {
    let mut dim = [1u16; 8];
    dim[0] = 3;
    for a in 0..3 {
        let d = vol.dims[a];
        ensure!(
            (1..=i16::MAX as usize).contains(&d),
            "volume dims {:?} do not fit a NIfTI-1 file (1..=32767 per axis)",
            vol.dims
        );
        dim[a + 1] = d as u16;
    }
    let ras = flip_ras_lps(&vol.world_from_voxel);
    ensure!(
        ras.iter().all(|v| v.is_finite()),
        "the volume's affine has non-finite entries"
    );
    let lin = ras.fixed_view::<3, 3>(0, 0).into_owned();
    let spacing = [0, 1, 2].map(|c| lin.column(c).norm());
    let mut pixdim = [1.0f32; 8];
    for a in 0..3 {
        pixdim[a + 1] = spacing[a] as f32;
    }
    let row = |i: usize| [0, 1, 2, 3].map(|j| ras[(i, j)] as f32);
    let mut descrip = b"usview label volume: MM-WHS codes (1000 + code: phantom tissue)".to_vec();
    descrip.resize(80, 0);
    let mut h = NiftiHeader {
        dim,
        datatype: NiftiType::Int16 as i16,
        bitpix: 16,
        pixdim,
        vox_offset: DATA_OFFSET as f32,
        scl_slope: 1.0,
        scl_inter: 0.0,
        xyzt_units: 2, // NIFTI_UNITS_MM
        descrip,
        sform_code: 2, // NIFTI_XFORM_ALIGNED_ANAT
        srow_x: row(0),
        srow_y: row(1),
        srow_z: row(2),
        qform_code: 0,
        quatern_b: 0.0,
        quatern_c: 0.0,
        quatern_d: 0.0,
        quatern_x: 0.0,
        quatern_y: 0.0,
        quatern_z: 0.0,
        magic: *b"n+1\0",
        endianness: nifti::Endianness::Little,
        ..NiftiHeader::default()
    };
    if let Some((q, qfac)) = rigid_quaternion(&lin, spacing) {
        h.qform_code = 2;
        h.pixdim[0] = qfac as f32;
        h.quatern_b = q.i as f32;
        h.quatern_c = q.j as f32;
        h.quatern_d = q.k as f32;
        h.quatern_x = ras[(0, 3)] as f32;
        h.quatern_y = ras[(1, 3)] as f32;
        h.quatern_z = ras[(2, 3)] as f32;
    }
    Ok(h)
}

/// The qform quaternion (`w >= 0`) and qfac of `lin = R * diag(spacing) * diag(1, 1, qfac)`,
/// or None when the columns are not orthogonal (a sheared affine has no qform).
fn rigid_quaternion(lin: &Matrix3<f64>, spacing: [f64; 3]) -> Option<(nalgebra::Quaternion<f64>, f64)> {
    if spacing.iter().any(|&s| s.is_nan() || s <= 0.0) {
        return None;
    }
    let mut r = *lin;
    for (c, &s) in spacing.iter().enumerate() {
        r.column_mut(c).iter_mut().for_each(|v| *v /= s);
    }
    let orthogonal = (0..3).all(|i| (i + 1..3).all(|j| r.column(i).dot(&r.column(j)).abs() < 1e-6));
    if !orthogonal {
        return None;
    }
    let qfac = if r.determinant() < 0.0 { -1.0 } else { 1.0 };
    if qfac < 0.0 {
        r.column_mut(2).iter_mut().for_each(|v| *v = -*v);
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)).into_inner();
    Some((if q.w < 0.0 { -q } else { q }, qfac))
}

/// Serialise a NIfTI-1 header (348 bytes, little endian) in the field order of the standard.
fn write_header_le(h: &NiftiHeader, out: &mut Vec<u8>) {
    let start = out.len();
    let i16s = |out: &mut Vec<u8>, v: i16| out.extend_from_slice(&v.to_le_bytes());
    let f32s = |out: &mut Vec<u8>, v: f32| out.extend_from_slice(&v.to_le_bytes());
    out.extend_from_slice(&h.sizeof_hdr.to_le_bytes());
    out.extend_from_slice(&h.data_type);
    out.extend_from_slice(&h.db_name);
    out.extend_from_slice(&h.extents.to_le_bytes());
    i16s(out, h.session_error);
    out.push(h.regular);
    out.push(h.dim_info);
    for &d in &h.dim {
        out.extend_from_slice(&d.to_le_bytes());
    }
    for v in [h.intent_p1, h.intent_p2, h.intent_p3] {
        f32s(out, v);
    }
    for v in [h.intent_code, h.datatype, h.bitpix, h.slice_start] {
        i16s(out, v);
    }
    for &v in &h.pixdim {
        f32s(out, v);
    }
    for v in [h.vox_offset, h.scl_slope, h.scl_inter] {
        f32s(out, v);
    }
    i16s(out, h.slice_end);
    out.push(h.slice_code);
    out.push(h.xyzt_units);
    for v in [h.cal_max, h.cal_min, h.slice_duration, h.toffset] {
        f32s(out, v);
    }
    out.extend_from_slice(&h.glmax.to_le_bytes());
    out.extend_from_slice(&h.glmin.to_le_bytes());
    let mut descrip = [0u8; 80];
    let n = h.descrip.len().min(80);
    descrip[..n].copy_from_slice(&h.descrip[..n]);
    out.extend_from_slice(&descrip);
    out.extend_from_slice(&h.aux_file);
    i16s(out, h.qform_code);
    i16s(out, h.sform_code);
    for v in [
        h.quatern_b,
        h.quatern_c,
        h.quatern_d,
        h.quatern_x,
        h.quatern_y,
        h.quatern_z,
    ] {
        f32s(out, v);
    }
    for &v in h.srow_x.iter().chain(&h.srow_y).chain(&h.srow_z) {
        f32s(out, v);
    }
    out.extend_from_slice(&h.intent_name);
    out.extend_from_slice(&h.magic);
    debug_assert_eq!(out.len() - start, HEADER_LEN);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::axis_aligned_affine;

    fn oblique_volume() -> LabelVolume {
        let rot = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::new(0.2, -0.7, 0.4)), 0.6);
        let lin = rot.matrix() * Matrix3::from_diagonal(&Vector3::new(0.8, 1.1, 1.7));
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin);
        m[(0, 3)] = -12.5;
        m[(1, 3)] = 40.0;
        m[(2, 3)] = 3.25;
        let dims = [5, 4, 3];
        let data = (0..60)
            .map(|i| [code::LV, code::RA, 0, code::MYO, code::LUNG][i % 5])
            .collect();
        LabelVolume::new(dims, data, m).unwrap()
    }

    #[test]
    fn header_bytes_parse_back_with_the_nifti_crate() {
        let h = label_header(&oblique_volume()).unwrap();
        let mut bytes = Vec::new();
        write_header_le(&h, &mut bytes);
        assert_eq!(bytes.len(), HEADER_LEN);
        let back = NiftiHeader::from_reader(&bytes[..]).unwrap();
        assert_eq!(back, h);
    }

    #[test]
    fn written_qform_equals_the_sform() {
        let vol = oblique_volume();
        for flip in [false, true] {
            let mut v = vol.clone();
            if flip {
                // A left-handed voxel grid: qfac = -1.
                for r in 0..3 {
                    v.world_from_voxel[(r, 1)] = -v.world_from_voxel[(r, 1)];
                }
            }
            let mut h = label_header(&v).unwrap();
            assert_eq!(h.qform_code, 2);
            // det(diag(-1, -1, 1)) = 1: the RAS and LPS linear parts have the same handedness.
            let left_handed = v.world_from_voxel.fixed_view::<3, 3>(0, 0).determinant() < 0.0;
            assert_eq!(left_handed, flip);
            assert_eq!(h.pixdim[0], if left_handed { -1.0 } else { 1.0 });
            let (s, src, _) = header_affine(Path::new("x"), &h).unwrap();
            assert_eq!(src, AffineSource::Sform(2));
            h.sform_code = 0;
            let (q, src, _) = header_affine(Path::new("x"), &h).unwrap();
            assert_eq!(src, AffineSource::Qform(2));
            assert!((s - q).abs().max() < 1e-5, "{s} vs {q}");
            assert!((flip_ras_lps(&s) - v.world_from_voxel).abs().max() < 1e-5);
        }
    }

    #[test]
    fn sheared_affine_has_no_qform() {
        let mut m = axis_aligned_affine([1.0; 3], [0.0; 3]);
        m[(0, 1)] = 0.3;
        let v = LabelVolume::new([2, 2, 2], vec![code::LV; 8], m).unwrap();
        assert_eq!(label_header(&v).unwrap().qform_code, 0);
    }

    #[test]
    fn quaternion_rotation_is_orthonormal() {
        for bcd in [[0.5, 0.5, 0.5], [0.0, 0.0, 1.0], [0.1, -0.2, 0.3], [0.0, 0.0, 0.0]] {
            let r = quaternion_rotation(bcd);
            assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
            assert!((r.determinant() - 1.0).abs() < 1e-12);
        }
        // b = c = d = 0.5: the cyclic permutation x -> y -> z -> x.
        let r = quaternion_rotation([0.5, 0.5, 0.5]);
        assert!(
            (r - Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0))
                .abs()
                .max()
                < 1e-12
        );
    }

    #[test]
    fn mapper_counts_unknown_values() {
        let mut m = LabelMapper::new([2, 2, 2]);
        assert_eq!(m.map(500), code::LV);
        assert_eq!(m.map(1023), code::LUNG);
        assert_eq!(m.map(7), code::BACKGROUND);
        assert_eq!(m.map(-3), code::BACKGROUND);
        assert_eq!(m.map(7), code::BACKGROUND);
        assert_eq!(m.map(i64::MAX), code::BACKGROUND);
        assert_eq!(
            m.unknown.into_iter().collect::<Vec<_>>(),
            vec![(-3, 1), (7, 2), (i64::MAX, 1)]
        );
        assert_eq!(LabelMapper::new([3, 4, 5]).voxel(2 + 3 * (1 + 4 * 4)), [2, 1, 4]);
    }

    #[test]
    fn scaling_follows_nibabel() {
        let mut h = NiftiHeader::default();
        for (slope, inter, want) in [
            (0.0, 0.0, None),
            (f32::NAN, f32::NAN, None),
            (1.0, 0.0, None),
            (1.0, f32::NAN, None),
            (5.0, 0.0, Some((5.0, 0.0))),
            (1.0, -1024.0, Some((1.0, -1024.0))),
        ] {
            h.scl_slope = slope;
            h.scl_inter = inter;
            assert_eq!(scaling(&h), want, "slope {slope} inter {inter}");
        }
    }

    #[test]
    fn saves_are_deterministic_and_gzip_has_no_timestamp() {
        let v = oblique_volume();
        let a = encode_label_nifti(&v, true).unwrap();
        let b = encode_label_nifti(&v, true).unwrap();
        assert_eq!(a, b);
        assert_eq!(&a[..2], &[0x1f, 0x8b]);
        assert_eq!(&a[4..8], &[0, 0, 0, 0], "gzip mtime must be 0");
        let raw = encode_label_nifti(&v, false).unwrap();
        assert_eq!(raw.len(), DATA_OFFSET + 2 * 60);
    }
}
