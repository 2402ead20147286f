#!/usr/bin/env python3
"""Foreign peer of `navi register`: the paired-point rigid fit written
independently with numpy's SVD (Arun/Umeyama) and, when scipy is present,
scipy.spatial.transform.Rotation.align_vectors. Prints one JSON object
{"numpy": 4x4 | null, "scipy": 4x4 | null, "missing": [...]}.

Usage: register_umeyama_peer.py FIXED.csv MOVING.csv (CSV header x_mm,y_mm,z_mm).
"""
import json
import sys


def read(path):
    with open(path) as f:
        lines = [l.strip() for l in f if l.strip()]
    assert lines[0].replace(" ", "") == "x_mm,y_mm,z_mm", lines[0]
    return [[float(v) for v in l.split(",")] for l in lines[1:]]


def main():
    out = {"numpy": None, "scipy": None, "missing": []}
    try:
        import numpy as np
    except ImportError:
        out["missing"].append("numpy")
        print(json.dumps(out))
        return
    f = np.array(read(sys.argv[1]))
    m = np.array(read(sys.argv[2]))
    cf, cm = f.mean(axis=0), m.mean(axis=0)
    # Arun et al. 1987 with Umeyama's sign correction.
    h = (m - cm).T @ (f - cf)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = cf - r @ cm
    out["numpy"] = t.tolist()
    try:
        from scipy.spatial.transform import Rotation
    except ImportError:
        out["missing"].append("scipy")
    else:
        rot, _ = Rotation.align_vectors(f - cf, m - cm)
        rs = rot.as_matrix()
        ts = np.eye(4)
        ts[:3, :3] = rs
        ts[:3, 3] = cf - rs @ cm
        out["scipy"] = ts.tolist()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
