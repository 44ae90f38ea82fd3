#!/usr/bin/env python3
"""Baselines for `usview bench slice`: the same plane of the same u8 volume sliced by
scipy.ndimage.map_coordinates(order=0) and by numpy flat np.take with precomputed coordinates.

Usage: bench_slice.py VOLUME.raw NX NY NZ COORDS.f64 H W REPEATS
VOLUME.raw is x-fastest u8; COORDS.f64 holds (H*W, 3) voxel coordinates (x, y, z) of every pixel,
NaN outside the sector. Prints one JSON line: median ms per slice of each baseline and checksums.
"""
import json
import sys
import time

import numpy as np
from scipy import ndimage


def main():
    vol_path, nx, ny, nz, coords_path, h, w, repeats = sys.argv[1:9]
    nx, ny, nz, h, w, repeats = map(int, (nx, ny, nz, h, w, repeats))
    vol = np.fromfile(vol_path, dtype=np.uint8).reshape(nz, ny, nx)  # C order: x fastest
    coords = np.fromfile(coords_path, dtype=np.float64).reshape(h * w, 3)
    inside = ~np.isnan(coords[:, 0])
    c = np.where(inside[:, None], coords, -10.0)
    # map_coordinates indexes (axis0, axis1, axis2) = (z, y, x)
    mc = np.ascontiguousarray(c[:, ::-1].T)
    # np.take: flat indices precomputed, out-of-volume pixels point at a zero voxel appended at the end
    r = np.floor(c + 0.5).astype(np.int64)
    ok = inside & (r[:, 0] >= 0) & (r[:, 0] < nx) & (r[:, 1] >= 0) & (r[:, 1] < ny) & (r[:, 2] >= 0) & (r[:, 2] < nz)
    flat_vol = np.concatenate([vol.reshape(-1), np.zeros(1, np.uint8)])
    idx = np.where(ok, r[:, 0] + nx * (r[:, 1] + ny * r[:, 2]), flat_vol.size - 1)

    def run_scipy():
        out = ndimage.map_coordinates(vol, mc, order=0, mode="constant", cval=0)
        out[~inside] = 0
        return out

    def run_take():
        return np.take(flat_vol, idx)

    # precomputed integer coordinates (not flat indices): numpy forms the flat index per call
    zi, yi, xi = (np.where(ok, r[:, a], 0) for a in (2, 1, 0))

    def run_take_coords():
        out = np.take(flat_vol, xi + nx * (yi + ny * zi))
        out[~ok] = 0
        return out

    res = {}
    for name, fn in (("scipy_map_coordinates", run_scipy), ("numpy_take", run_take), ("numpy_take_coords", run_take_coords)):
        fn()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            out = fn()
            ts.append((time.perf_counter() - t) * 1e3)
        res[name] = {"median_ms": float(np.median(ts)), "checksum": int(out.astype(np.uint64).sum())}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
