#!/usr/bin/env python3
"""Writes the tiny NIfTI-1 fixtures of tests/nifti.rs into tests/data/nifti/.

Run with the project's Python (it has numpy and nibabel):

    . scripts/env.sh && "$USVIEW_PYTHON" tests/data/make_nifti_fixtures.py

The headers are built with nibabel's own `Nifti1Header` (field by field, so that every variant
-- qform only, qfac = -1, scl_slope, big endian, pixdim only -- is exactly what we ask for) and
the voxel data is appended in Fortran order. Every good fixture is then read back with
`nibabel.load`, and a JSON sidecar (`<name>.json`) records what nibabel (not our Rust code)
computes from it:

- `world_from_voxel_lps`: nibabel's affine (sform when sform_code > 0, else qform when
  qform_code > 0, else the NIfTI "method 1" pixdim scaling -- nibabel's `get_best_affine` would
  use the Analyze base affine there; NIfTI and usview use method 1), converted from the NIfTI RAS+
  world to usview's LPS world: x and y negated, i.e. `diag(-1, -1, 1, 1) @ affine`;
- `labels`: per known file label value (MM-WHS codes, the valve codes 421/551 and the phantom
  tissue codes 1020-1025) its voxel count and the LPS world coordinates of its voxel centroid;
- `unknown`: counts of the label values usview does not know (it maps them to background).

The output is deterministic (seeded random bytes, gzip with mtime 0), so rerunning the script
leaves the committed files unchanged.
"""

import gzip
import json
import math
from pathlib import Path

import nibabel as nib
import numpy as np

OUT = Path(__file__).resolve().parent / "nifti"
SHAPE = (12, 10, 8)
# File label values usview knows (anatomy::code::from_file_label).
KNOWN = [205, 420, 421, 500, 550, 551, 600, 820, 850] + list(range(1020, 1026))
LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def base_labels():
    """12x10x8 boxes of MM-WHS labels, asymmetric so that any axis mix-up moves a centroid."""
    lab = np.zeros(SHAPE, dtype=np.int64)
    lab[2:6, 2:5, 1:4] = 500  # LV
    lab[6:10, 2:5, 1:4] = 600  # RV
    lab[2:6, 5:8, 4:7] = 420  # LA
    lab[6:10, 5:8, 4:7] = 550  # RA
    lab[1, 2:5, 1:4] = 205  # MYO
    lab[5:7, 8, 2:5] = 820  # AO
    lab[9:11, 8:10, 0:2] = 850  # PA
    lab[0, 0:3, 0:8] = 1020  # cardiac wall (phantom tissue)
    lab[0:3, 9, 6:8] = 1023  # lung (phantom tissue)
    lab[3, 5, 4] = 421  # MV (usview internal code)
    lab[7, 5, 4] = 551  # TV (usview internal code)
    lab[11, 0:2, 0:2] = 7  # unknown value
    lab[11, 9, 7] = 999  # unknown value
    return lab


def u8_friendly(lab):
    """The label set stored as uint8 with scl_slope = 5: every value must be a multiple of 5."""
    lab = lab.copy()
    lab[lab == 421] = 420
    lab[lab == 551] = 550
    lab[lab == 1023] = 1020
    lab[(lab == 7) | (lab == 999)] = 995
    return lab


def rotation(axis, angle_deg):
    axis = np.asarray(axis, dtype=np.float64)
    axis /= np.linalg.norm(axis)
    a = math.radians(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * (k @ k)


def affine(lin, offset):
    m = np.eye(4)
    m[:3, :3] = lin
    m[:3, 3] = offset
    return m


def header(dtype, shape, endian="<"):
    hdr = nib.Nifti1Header(endianness=endian)
    hdr.set_data_dtype(dtype)
    hdr.set_data_shape(shape)
    hdr.set_xyzt_units("mm")
    hdr["vox_offset"] = 352
    hdr["scl_slope"] = np.nan  # nibabel's "no scaling"
    hdr["scl_inter"] = np.nan
    hdr["magic"] = b"n+1"
    hdr["sform_code"] = 0
    hdr["qform_code"] = 0
    return hdr


def set_sform(hdr, aff, code=1):
    hdr["sform_code"] = code
    hdr["srow_x"], hdr["srow_y"], hdr["srow_z"] = aff[0], aff[1], aff[2]
    hdr["pixdim"][1:4] = np.linalg.norm(aff[:3, :3], axis=0)


def set_qform_raw(hdr, bcd, offset, spacing, qfac, code=1):
    hdr["qform_code"] = code
    hdr["quatern_b"], hdr["quatern_c"], hdr["quatern_d"] = bcd
    hdr["qoffset_x"], hdr["qoffset_y"], hdr["qoffset_z"] = offset
    pix = hdr["pixdim"].copy()
    pix[0] = qfac
    pix[1:4] = spacing
    hdr["pixdim"] = pix


def file_bytes(hdr, data):
    dt = hdr.get_data_dtype()
    body = np.asarray(data).astype(dt).tobytes(order="F")
    return hdr.binaryblock + b"\0\0\0\0" + body


def write(name, raw):
    path = OUT / name
    if name.endswith(".gz"):
        raw = gzip.compress(raw, compresslevel=9, mtime=0)
    path.write_bytes(raw)
    return path


def method1_affine(hdr):
    pix = hdr["pixdim"]
    return np.diag([float(pix[1]), float(pix[2]), float(pix[3]), 1.0])


def sidecar(path, note):
    """What nibabel reads from `path`: affine (LPS), label counts and centroids."""
    img = nib.load(str(path))
    hdr = img.header
    if int(hdr["sform_code"]) > 0:
        src, aff = "sform", hdr.get_sform()
    elif int(hdr["qform_code"]) > 0:
        src, aff = "qform", hdr.get_qform()
    else:
        src, aff = "pixdim", method1_affine(hdr)
    if src != "pixdim":
        assert np.array_equal(aff, img.affine), path
    aff_lps = LPS_FROM_RAS @ aff
    vals = np.asarray(img.get_fdata(dtype=np.float64))
    lab = np.rint(vals).astype(np.int64)
    assert np.all(np.abs(vals - lab) < 1e-3), path
    labels, unknown = {}, {}
    for v, n in zip(*np.unique(lab, return_counts=True)):
        v, n = int(v), int(n)
        if v == 0:
            continue
        if v not in KNOWN:
            unknown[str(v)] = n
            continue
        idx = np.argwhere(lab == v).astype(np.float64).mean(axis=0)
        c = aff_lps @ np.r_[idx, 1.0]
        labels[str(v)] = {"count": n, "centroid_lps": [float(x) for x in c[:3]]}
    out = {
        "file": path.name,
        "note": note,
        "dtype": str(hdr.get_data_dtype()),
        "shape": [int(s) for s in img.shape],
        "affine_source": src,
        "world_from_voxel_lps": [[float(x) for x in row] for row in aff_lps],
        "labels": labels,
        "unknown": unknown,
    }
    side = path.parent / (path.name.split(".")[0] + ".json")
    side.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")


def good(name, hdr, data, note):
    sidecar(write(name, file_bytes(hdr, data)), note)


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    for old in OUT.iterdir():
        old.unlink()
    lab = base_labels()

    # int16, sform only (code 1), axis aligned, anisotropic, offset.
    h = header(np.int16, SHAPE)
    set_sform(h, affine(np.diag([0.8, 0.9, 1.2]), [-30.5, 12.0, 7.25]))
    good("int16_sform.nii.gz", h, lab, "int16, sform only, axis aligned")

    # uint16, qform only with qfac = -1 and a rotation that permutes the axes (b=c=d=0.5: exact).
    h = header(np.uint16, SHAPE)
    set_qform_raw(h, (0.5, 0.5, 0.5), (10.5, -20.25, 30.0), (1.0, 1.5, 2.0), qfac=-1.0)
    good("uint16_qform_qfac.nii", h, lab, "uint16, qform only, qfac -1, permuted axes")

    # int32, oblique sform (rotation + anisotropic spacing + offset); a *different* qform is also
    # present (code 1) so that a reader preferring the qform would fail.
    h = header(np.int32, SHAPE)
    lin = rotation([0.3, -0.5, 0.8], 23.0) @ np.diag([0.7, 1.1, 1.6])
    set_qform_raw(h, (0.0, 0.0, 0.0), (1.0, 2.0, 3.0), (1.0, 1.0, 1.0), qfac=1.0)
    set_sform(h, affine(lin, [-40.5, 12.25, 88.0]), code=2)
    good("int32_oblique.nii.gz", h, lab, "int32, oblique sform code 2 over a different qform")

    # float32 with float noise, flipped axes (negative spacing on x and z), like many CT files.
    h = header(np.float32, SHAPE)
    set_sform(h, affine(np.diag([-0.9, 1.1, -1.3]), [55.0, -60.0, 20.0]))
    noise = np.where(np.indices(SHAPE).sum(axis=0) % 2 == 0, 1e-4, -1e-4)
    good("float32_flipped.nii", h, lab.astype(np.float64) + np.where(lab != 0, noise, 0.0),
         "float32 with 1e-4 noise, negative spacing on x and z")

    # uint8 with scl_slope = 5 (MM-WHS values do not fit in a byte otherwise).
    h = header(np.uint8, SHAPE)
    set_sform(h, affine(np.diag([1.25, 1.25, 2.5]), [0.0, 0.0, 0.0]))
    h["scl_slope"], h["scl_inter"] = 5.0, 0.0
    lab8 = u8_friendly(lab)
    good("uint8_scaled.nii.gz", h, lab8 // 5, "uint8 storage with scl_slope 5")

    # int16, big endian, sform.
    h = header(np.dtype(">i2"), SHAPE, endian=">")
    set_sform(h, affine(rotation([0, 0, 1], 90.0) @ np.diag([0.5, 0.6, 0.7]), [5.0, 6.0, 7.0]))
    good("int16_bigendian.nii", h, lab, "big-endian int16, sform rotated 90 deg about z")

    # int16 with neither sform nor qform: NIfTI method 1 (pixdim scaling, origin at voxel 0).
    h = header(np.int16, SHAPE)
    pix = h["pixdim"].copy()
    pix[1:4] = (0.75, 0.8, 1.5)
    h["pixdim"] = pix
    good("int16_pixdim.nii", h, lab, "int16, sform_code = qform_code = 0 (method 1)")

    # ---- bad files ----
    rng = np.random.default_rng(20261201)
    write("bad_random.nii", rng.integers(0, 256, 700, dtype=np.uint8).tobytes())
    (OUT / "bad_random_bytes.nii.gz").write_bytes(rng.integers(0, 256, 700, dtype=np.uint8).tobytes())
    h = header(np.int16, SHAPE)
    set_sform(h, affine(np.eye(3), [0, 0, 0]))
    full = gzip.compress(file_bytes(h, lab), compresslevel=9, mtime=0)
    (OUT / "bad_truncated.nii.gz").write_bytes(full[: len(full) * 2 // 3])
    (OUT / "bad_corrupt.nii.gz").write_bytes(full[:10] + bytes(rng.integers(0, 256, 400, dtype=np.uint8)))

    h = header(np.int16, SHAPE + (2,))
    set_sform(h, affine(np.eye(3), [0, 0, 0]))
    write("bad_4d.nii.gz", file_bytes(h, np.stack([lab, lab], axis=-1)))

    h = header(np.int16, SHAPE)
    set_qform_raw(h, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 1.0), qfac=1.0)
    write("bad_zero_spacing.nii", file_bytes(h, lab))

    h = header(np.int16, SHAPE)
    pix = h["pixdim"].copy()
    pix[3] = np.nan
    h["pixdim"] = pix
    write("bad_nan_spacing.nii", file_bytes(h, lab))

    h = header(np.int16, SHAPE)
    set_sform(h, affine(np.array([[1.0, 2.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [0, 0, 0]))
    write("bad_singular.nii", file_bytes(h, lab))

    h = header(np.int16, SHAPE)
    set_sform(h, affine(np.eye(3), [0, 0, 0]))
    nolab = np.where(np.isin(lab, [205, 7, 999, 1020]), lab, 0)
    write("bad_no_labels.nii.gz", file_bytes(h, nolab))

    h = header(np.float32, SHAPE)
    set_sform(h, affine(np.eye(3), [0, 0, 0]))
    frac = lab.astype(np.float64)
    frac[4, 3, 2] = 500.5
    write("bad_nonintegral.nii", file_bytes(h, frac))

    h = header(np.complex64, SHAPE)
    set_sform(h, affine(np.eye(3), [0, 0, 0]))
    write("bad_complex.nii", file_bytes(h, lab.astype(np.complex64)))

    total = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"wrote {len(list(OUT.iterdir()))} files, {total} bytes, into {OUT}")
    assert total < 200_000


if __name__ == "__main__":
    main()
