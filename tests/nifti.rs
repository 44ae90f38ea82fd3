//! NIfTI label loading and saving against files and numbers from nibabel.
//!
//! The fixtures in `tests/data/nifti/` were written by `tests/data/make_nifti_fixtures.py` with
//! nibabel; each good fixture has a JSON sidecar with nibabel's affine (converted to usview's LPS
//! world) and the per-label voxel counts and LPS centroids nibabel/numpy computed. The last test
//! has nibabel read files we wrote (skipped with a note when `USVIEW_PYTHON` is unset).

use nalgebra::{Matrix3, Matrix4, Point3, Rotation3, Unit, Vector3};
use serde_json::Value;
use std::path::{Path, PathBuf};
use usview::anatomy::code;
use usview::volume::nifti::{
    flip_ras_lps, load_label_nifti, load_label_nifti_report, load_label_nifti_with, save_label_nifti, AffineSource,
    LoadOptions, NiftiLoadReport,
};
use usview::volume::LabelVolume;

const GOOD: [&str; 7] = [
    "int16_sform.nii.gz",
    "uint16_qform_qfac.nii",
    "int32_oblique.nii.gz",
    "float32_flipped.nii",
    "uint8_scaled.nii.gz",
    "int16_bigendian.nii",
    "int16_pixdim.nii",
];

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/nifti")
        .join(name)
}

fn sidecar(name: &str) -> Value {
    let stem = name.split('.').next().unwrap();
    let text = std::fs::read_to_string(fixture(&format!("{stem}.json"))).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn raw_labels() -> LoadOptions {
    LoadOptions {
        derive_valves: false,
        ..Default::default()
    }
}

fn load_raw(name: &str) -> (LabelVolume, NiftiLoadReport) {
    load_label_nifti_report(&fixture(name), &raw_labels()).unwrap_or_else(|e| panic!("{e}"))
}

fn matrix_from_json(v: &Value) -> Matrix4<f64> {
    let mut m = Matrix4::zeros();
    for r in 0..4 {
        for c in 0..4 {
            m[(r, c)] = v[r][c].as_f64().unwrap();
        }
    }
    m
}

#[test]
fn good_fixtures_match_nibabel() {
    for name in GOOD {
        let (vol, report) = load_raw(name);
        let side = sidecar(name);
        let shape: Vec<usize> = side["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(vol.dims.to_vec(), shape, "{name}: dims");

        let want = matrix_from_json(&side["world_from_voxel_lps"]);
        let err = (vol.world_from_voxel - want).abs().max();
        assert!(
            err < 1e-9,
            "{name}: affine off by {err}\n ours {}\n nibabel {want}",
            vol.world_from_voxel
        );

        let source = match report.affine_source {
            AffineSource::Sform(_) => "sform",
            AffineSource::Qform(_) => "qform",
            AffineSource::Pixdim => "pixdim",
        };
        assert_eq!(source, side["affine_source"].as_str().unwrap(), "{name}: affine source");

        let labels = side["labels"].as_object().unwrap();
        let mut seen = vec![code::BACKGROUND];
        for (label, entry) in labels {
            let c = code::from_file_label(label.parse().unwrap()).unwrap();
            seen.push(c);
            let n = entry["count"].as_u64().unwrap() as usize;
            assert_eq!(vol.count(c), n, "{name}: count of label {label}");
            let cj = &entry["centroid_lps"];
            let want = Point3::new(
                cj[0].as_f64().unwrap(),
                cj[1].as_f64().unwrap(),
                cj[2].as_f64().unwrap(),
            );
            let got = vol.centroid_world(c).unwrap();
            assert!(
                (got - want).norm() < 1e-6,
                "{name}: centroid of {label}: {got} vs nibabel {want}"
            );
        }
        for (c, n) in vol.histogram() {
            assert!(
                seen.contains(&c),
                "{name}: code {c} ({n} voxels) not in nibabel's labels"
            );
        }

        let unknown: Vec<(i64, usize)> = side["unknown"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.parse().unwrap(), v.as_u64().unwrap() as usize))
            .collect();
        let mut unknown_sorted = unknown.clone();
        unknown_sorted.sort_unstable();
        assert_eq!(report.unknown_labels, unknown_sorted, "{name}: unknown label counts");
        assert!(
            report.unknown_voxels() > 0,
            "{name}: the fixtures all carry unknown values"
        );
        assert_eq!(report.valves, None);
    }
}

#[test]
fn storage_types_scaling_and_sources_are_reported() {
    use nifti::NiftiType::*;
    let cases = [
        ("int16_sform.nii.gz", Int16, AffineSource::Sform(1), None),
        ("uint16_qform_qfac.nii", Uint16, AffineSource::Qform(1), None),
        ("int32_oblique.nii.gz", Int32, AffineSource::Sform(2), None),
        ("float32_flipped.nii", Float32, AffineSource::Sform(1), None),
        ("uint8_scaled.nii.gz", Uint8, AffineSource::Sform(1), Some((5.0, 0.0))),
        ("int16_bigendian.nii", Int16, AffineSource::Sform(1), None),
        ("int16_pixdim.nii", Int16, AffineSource::Pixdim, None),
    ];
    for (name, datatype, source, scaling) in cases {
        let (_, r) = load_raw(name);
        assert_eq!(
            (r.datatype, r.affine_source, r.scaling, r.mm_per_unit),
            (datatype, source, scaling, 1.0),
            "{name}"
        );
    }
}

#[test]
fn axis_orientation_is_carried_by_the_affine() {
    // The same label boxes under different affines: the voxel data is never reordered, so every
    // fixture has LV at voxels [2..6, 2..5, 1..4], RV at [6..10, 2..5, 1..4], LA at [2..6, 5..8, 4..7].
    for name in GOOD {
        let (vol, _) = load_raw(name);
        assert_eq!(vol.get(2, 2, 1), code::LV, "{name}");
        assert_eq!(vol.get(6, 2, 1), code::RV, "{name}");
        assert_eq!(vol.get(2, 5, 4), code::LA, "{name}");
    }
    // float32_flipped: RAS diag(-0.9, 1.1, -1.3) is LPS diag(0.9, -1.1, -1.3).
    let (vol, _) = load_raw("float32_flipped.nii");
    let lin = vol.world_from_voxel.fixed_view::<3, 3>(0, 0).into_owned();
    assert!(
        (lin - Matrix3::from_diagonal(&Vector3::new(0.9, -1.1, -1.3)))
            .abs()
            .max()
            < 1e-6
    );
    // qform with qfac = -1 is left-handed.
    let (vol, _) = load_raw("uint16_qform_qfac.nii");
    assert!(vol.world_from_voxel.fixed_view::<3, 3>(0, 0).determinant() < 0.0);
}

#[test]
fn valves_are_derived_by_default() {
    let path = fixture("int16_sform.nii.gz");
    let raw = load_label_nifti_with(&path, &raw_labels()).unwrap();
    let (vol, report) = load_label_nifti_report(&path, &LoadOptions::default()).unwrap();
    let (mv, tv) = report.valves.expect("valves derived");
    assert!(mv > raw.count(code::MV) && tv > raw.count(code::TV), "MV {mv}, TV {tv}");
    assert_eq!(vol.count(code::MV), mv + raw.count(code::MV));
    assert_eq!(vol.count(code::TV), tv + raw.count(code::TV));
    assert!(vol.count(code::LA) < raw.count(code::LA) && vol.count(code::LV) < raw.count(code::LV));
    assert!(vol.count(code::RA) < raw.count(code::RA) && vol.count(code::RV) < raw.count(code::RV));
    assert_eq!(load_label_nifti(&path).unwrap(), vol);
    // A narrower band paints fewer voxels.
    let narrow = LoadOptions {
        valve_half_width_mm: 0.5,
        ..Default::default()
    };
    let (_, r) = load_label_nifti_report(&path, &narrow).unwrap();
    assert!(r.valves.unwrap().0 < mv);
    let bad = LoadOptions {
        valve_half_width_mm: f64::NAN,
        ..Default::default()
    };
    let e = load_label_nifti_with(&path, &bad).unwrap_err().to_string();
    assert!(e.contains("valve half width"), "{e}");
}

#[test]
fn gzip_is_detected_from_the_content() {
    let dir = tempfile::tempdir().unwrap();
    let renamed = dir.path().join("really_gzip.nii");
    std::fs::copy(fixture("int16_sform.nii.gz"), &renamed).unwrap();
    let a = load_label_nifti_with(&renamed, &raw_labels()).unwrap();
    let (b, _) = load_raw("int16_sform.nii.gz");
    assert_eq!(a, b);
}

#[test]
fn bad_files_fail_with_one_line_messages() {
    let cases = [
        ("bad_random.nii", "not a NIfTI-1 file"),
        ("bad_random_bytes.nii.gz", "not a NIfTI-1 file"),
        ("bad_truncated.nii.gz", "gzip"),
        ("bad_corrupt.nii.gz", "gzip"),
        ("bad_4d.nii.gz", "4-D image"),
        ("bad_zero_spacing.nii", "zero or non-finite voxel spacing"),
        ("bad_nan_spacing.nii", "zero or non-finite voxel spacing"),
        ("bad_singular.nii", "singular voxel-to-world affine"),
        ("bad_no_labels.nii.gz", "no known cardiac label"),
        (
            "bad_nonintegral.nii",
            "non-integral label value 500.5 at voxel [4, 3, 2]",
        ),
        ("bad_complex.nii", "unsupported datatype complex64"),
        ("does_not_exist.nii.gz", "cannot open"),
    ];
    for (name, cause) in cases {
        let err = match load_label_nifti(&fixture(name)) {
            Ok(v) => panic!("{name}: loaded a {:?} volume", v.dims),
            Err(e) => e.to_string(),
        };
        println!("{name}: {err}");
        assert!(!err.contains('\n'), "{name}: multi-line message {err:?}");
        assert!(err.contains(name), "{name}: message does not name the file: {err}");
        assert!(err.contains(cause), "{name}: expected {cause:?} in {err:?}");
    }
    // The no-label message lists what was there.
    let err = load_label_nifti(&fixture("bad_no_labels.nii.gz"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("205: 9 voxels") && err.contains("7: 4 voxels"), "{err}");
}

/// An oblique, anisotropic, left-handed volume carrying every code usview writes.
fn oblique_volume() -> LabelVolume {
    let rot = Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(0.4, 0.1, -0.9)), 0.8);
    let lin = rot.matrix() * Matrix3::from_diagonal(&Vector3::new(0.7, -1.2, 1.9));
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin);
    m[(0, 3)] = -63.4;
    m[(1, 3)] = 17.9;
    m[(2, 3)] = 102.3;
    let dims = [9, 7, 5];
    let codes = [
        code::BACKGROUND,
        code::RV,
        code::LV,
        code::RA,
        code::LA,
        code::MV,
        code::TV,
        code::AO,
        code::MYO,
        code::PA,
        code::CARDIAC_WALL,
        code::PERICARDIUM,
        code::CHEST_WALL,
        code::LUNG,
        code::SOFT_TISSUE,
        code::RIB,
    ];
    let data = (0..dims.iter().product::<usize>())
        .map(|i| codes[(i * 7 + i / 9) % codes.len()])
        .collect();
    LabelVolume::new(dims, data, m).unwrap()
}

#[test]
fn oblique_round_trip_and_byte_identical_saves() {
    let dir = tempfile::tempdir().unwrap();
    let vol = oblique_volume();
    for name in ["a.nii.gz", "a.nii"] {
        let path = dir.path().join(name);
        save_label_nifti(&vol, &path).unwrap();
        let back = load_label_nifti_with(&path, &raw_labels()).unwrap();
        assert_eq!(back.dims, vol.dims, "{name}");
        assert_eq!(back.data, vol.data, "{name}");
        // The file stores the affine as float32.
        let err = (back.world_from_voxel - vol.world_from_voxel).abs().max();
        assert!(err < 1e-4, "{name}: affine off by {err}");

        // Same input, same bytes.
        let again = dir.path().join(format!("b_{name}"));
        save_label_nifti(&vol, &again).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), std::fs::read(&again).unwrap(), "{name}");
        // A loaded volume (float32 affine already) saves and loads back exactly.
        let resaved = dir.path().join(format!("c_{name}"));
        save_label_nifti(&back, &resaved).unwrap();
        assert_eq!(load_label_nifti_with(&resaved, &raw_labels()).unwrap(), back, "{name}");
    }
    // No temporary files are left behind.
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left.len(), 6, "{left:?}");

    // Fixtures survive load -> save -> load exactly (their affines are float32 already).
    for name in GOOD {
        let (vol, _) = load_raw(name);
        let path = dir.path().join(format!("re_{name}"));
        save_label_nifti(&vol, &path).unwrap();
        assert_eq!(load_label_nifti_with(&path, &raw_labels()).unwrap(), vol, "{name}");
    }
    assert!(save_label_nifti(&vol, &dir.path().join("x.img")).is_err());
}

#[test]
fn nibabel_reads_our_files() {
    let Some(python) = std::env::var_os("USVIEW_PYTHON") else {
        println!("note: USVIEW_PYTHON is unset; skipping the nibabel check (run `. scripts/env.sh` first)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let vol = oblique_volume();
    let mut vol_rigid = oblique_volume();
    // A right-handed variant too (qfac = +1).
    for r in 0..3 {
        vol_rigid.world_from_voxel[(r, 1)] = -vol_rigid.world_from_voxel[(r, 1)];
    }
    let vol_rigid = LabelVolume::new(vol_rigid.dims, vol_rigid.data, vol_rigid.world_from_voxel).unwrap();
    for (name, v) in [("ours.nii.gz", &vol), ("ours_rh.nii", &vol_rigid)] {
        let path = dir.path().join(name);
        save_label_nifti(v, &path).unwrap();
        let script = r#"
import json, sys
import nibabel as nib, numpy as np
img = nib.load(sys.argv[1])
h = img.header
data = np.asanyarray(img.dataobj)
print(json.dumps({
    "dtype": str(data.dtype),
    "shape": list(data.shape),
    "sform_code": int(h["sform_code"]),
    "qform_code": int(h["qform_code"]),
    "affine": img.affine.tolist(),
    "qform": h.get_qform().tolist(),
    "data": data.ravel(order="F").astype(int).tolist(),
}))
"#;
        let out = std::process::Command::new(&python)
            .arg("-c")
            .arg(script)
            .arg(&path)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "nibabel failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let got: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(got["dtype"], "int16", "{name}");
        assert_eq!(got["sform_code"], 2, "{name}");
        assert_eq!(got["qform_code"], 2, "{name}");
        let shape: Vec<u64> = got["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(shape, v.dims.iter().map(|&d| d as u64).collect::<Vec<_>>(), "{name}");
        // nibabel's affine is RAS: it must equal our loader's affine converted back, exactly
        // (both read the same float32 sform), and the original within float32 precision.
        let ours = load_label_nifti_with(&path, &raw_labels()).unwrap();
        let affine = matrix_from_json(&got["affine"]);
        assert!(
            (affine - flip_ras_lps(&ours.world_from_voxel)).abs().max() < 1e-9,
            "{name}: {affine}"
        );
        assert!(
            (affine - flip_ras_lps(&v.world_from_voxel)).abs().max() < 1e-4,
            "{name}"
        );
        let qform = matrix_from_json(&got["qform"]);
        assert!(
            (qform - affine).abs().max() < 1e-4,
            "{name}: qform {qform} vs sform {affine}"
        );
        let data: Vec<i64> = got["data"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_i64().unwrap())
            .collect();
        let want: Vec<i64> = v.data.iter().map(|&c| code::to_mmwhs(c) as i64).collect();
        assert_eq!(data, want, "{name}: voxel values");
    }
}

/// Our own `.nii` of `vol` with `patch` applied to its bytes, loaded back without valves.
fn load_patched(vol: &LabelVolume, patch: impl FnOnce(&mut Vec<u8>)) -> (LabelVolume, NiftiLoadReport) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.nii");
    save_label_nifti(vol, &path).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    patch(&mut bytes);
    std::fs::write(&path, &bytes).unwrap();
    load_label_nifti_report(&path, &raw_labels()).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn header_variants_other_writers_produce() {
    let vol = oblique_volume();
    let (plain, _) = load_patched(&vol, |_| {});
    // 4-D with a single volume (dim[0] = 4, dim[4] = 1) is a 3-D volume.
    let (v, _) = load_patched(&vol, |b| b[40..42].copy_from_slice(&4u16.to_le_bytes()));
    assert_eq!(v, plain);
    // vox_offset beyond 352 with padding and no extensions: the data starts at vox_offset.
    let (v, _) = load_patched(&vol, |b| {
        b[108..112].copy_from_slice(&368f32.to_le_bytes());
        b.splice(352..352, [0xAAu8; 16]);
    });
    assert_eq!(v, plain);
    // Spatial unit metres (xyzt_units = 1): the affine is converted to millimetres.
    let (v, r) = load_patched(&vol, |b| b[123] = 1);
    assert_eq!(r.mm_per_unit, 1000.0);
    let scaled = plain.world_from_voxel.fixed_view::<3, 4>(0, 0) * 1000.0;
    assert!((v.world_from_voxel.fixed_view::<3, 4>(0, 0) - scaled).abs().max() < 1e-9);
    // sform_code 0: the qform we also write gives the same affine (float32 precision).
    let (v, r) = load_patched(&vol, |b| b[254..256].copy_from_slice(&0i16.to_le_bytes()));
    assert_eq!(r.affine_source, AffineSource::Qform(2));
    assert!((v.world_from_voxel - plain.world_from_voxel).abs().max() < 1e-4);
}
