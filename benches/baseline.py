"""The Python a user would otherwise write for `damwatch analyze`: laspy reading, numpy per-field
SVD plane fits with two rounds of 3-sigma residual clipping, and the comparison of normals and
centroids. Used by benches/analyze.sh as the same-run baseline.

usage: python baseline.py REF.las CUR.las FIELD_SIZE_M OUT.json
"""
import json
import sys
import time

import laspy
import numpy as np


def read(path):
    las = laspy.read(path)
    return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])


def frame_of(ref):
    c = ref.mean(axis=0)
    _, _, vt = np.linalg.svd(ref[:: max(1, len(ref) // 200000)] - c, full_matrices=False)
    w = vt[2]
    if w[0] + w[1] < 0:
        w = -w
    u = np.cross([0.0, 0.0, 1.0], w)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    return c, u, v, w


def fit_fields(xyz, frame, size, origin_uv=None):
    c, u, v, w = frame
    d = xyz - c
    uu, vv = d @ u, d @ v
    if origin_uv is None:
        origin_uv = (uu.min(), vv.min())
    col = np.floor((uu - origin_uv[0]) / size).astype(np.int64)
    row = np.floor((vv - origin_uv[1]) / size).astype(np.int64)
    key = row * 100000 + col
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    bounds = np.flatnonzero(np.diff(key_sorted)) + 1
    groups = np.split(order, bounds)
    out = {}
    for g in groups:
        if len(g) < 10:
            continue
        p = xyz[g] - xyz[g[0]]
        for _ in range(3):  # fit, clip, refit, clip, refit
            m = p.mean(axis=0)
            _, s, vt = np.linalg.svd(p - m, full_matrices=False)
            n = vt[2]
            r = (p - m) @ n
            rms = np.sqrt((r * r).mean())
            keep = np.abs(r) <= 3 * rms
            if keep.all():
                break
            p = p[keep]
        m = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - m, full_matrices=False)
        n = vt[2]
        if n @ w < 0:
            n = -n
        k = int(key_sorted[np.searchsorted(key_sorted, key[g[0]])])
        out[k] = (m + xyz[g[0]], n, float(rms), len(p))
    return out, origin_uv


def main():
    ref_path, cur_path, size, out_path = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
    t0 = time.perf_counter()
    ref = read(ref_path)
    cur = read(cur_path)
    t1 = time.perf_counter()
    frame = frame_of(ref)
    fr, origin = fit_fields(ref, frame, size)
    fc, _ = fit_fields(cur, frame, size, origin)
    rows = []
    for k, (c1, n1, rms1, _) in fr.items():
        if k not in fc:
            continue
        c2, n2, rms2, _ = fc[k]
        ang = np.arctan2(np.linalg.norm(np.cross(n1, n2)), n1 @ n2) * 200 / np.pi
        s = float(np.linalg.norm(c2 - c1))
        rows.append({"key": k, "angle_gon": float(ang), "s_m": s})
    t2 = time.perf_counter()
    json.dump({"fields": rows}, open(out_path, "w"))
    print(json.dumps({"read_s": t1 - t0, "fit_compare_s": t2 - t1, "total_s": t2 - t0,
                      "points": int(len(ref) + len(cur)), "fields": len(rows)}))


if __name__ == "__main__":
    main()
