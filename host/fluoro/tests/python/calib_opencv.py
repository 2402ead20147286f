#!/usr/bin/env python3
"""OpenCV peer of `navi fluoro calibrate` (host/fluoro/tests/calib_opencv.rs).

Usage: calib_opencv.py DIR   (DIR from `navi fluoro render`: viewNN.png + truth.json)

Detects the symmetric circle grid with cv2.findCirclesGrid, calibrates with
cv2.calibrateCamera (CALIB_THIN_PRISM_MODEL: k1 k2 p1 p2 k3 s1..s4, the
model family of the rendering camera), and prints one JSON object with the
reprojection RMS and the errors against the ground truth, computed the same
way as navi_fluoro::eval (K errors, distortion-field RMS over a 33x25 grid,
projection RMS of the true board points through the estimated poses).
OpenCV's grid labelling (its own 180-degree choice) is matched to the truth's
before calibrating, so the labelling is not held against it.
"""
import json
import os
import sys

import cv2
import numpy as np


def truth_dist(d):
    # navi (a0 a1 a2 | p0 p1 p2 p3 | s0 s1), p2 = p3 = 0 in renders, to
    # OpenCV (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4): p1 = navi p1, p2 = navi p0.
    a, p, s = d["radial"], d["tangential"], d["prism"]
    assert p[2] == 0.0 and p[3] == 0.0, "render with p2 = p3 = 0 for OpenCV"
    return np.array([a[0], a[1], p[1], p[0], a[2], 0, 0, 0, s[0], 0, s[1], 0], dtype=np.float64)


def main():
    d = sys.argv[1]
    truth = json.load(open(os.path.join(d, "truth.json")))
    cam = truth["camera"]
    spec = truth["pattern"].split(":")
    cols, rows = (int(v) for v in spec[1].split("x"))
    pitch = float(spec[2])
    obj = np.array([[c * pitch, r * pitch, 0.0] for r in range(rows) for c in range(cols)], np.float32)
    w, h = cam["image_size"]
    objs, imgs, found, idx = [], [], [], []
    for k, name in enumerate(truth["images"]):
        img = cv2.imread(os.path.join(d, name), cv2.IMREAD_GRAYSCALE)
        ok, centres = cv2.findCirclesGrid(img, (cols, rows), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
        if not ok:
            found.append(False)
            continue
        found.append(True)
        c = centres.reshape(-1, 2).astype(np.float64)
        t = np.array(truth["centres_px"][k], np.float64)
        # Match OpenCV's labelling to the truth's (nearest true centre).
        order = [int(np.argmin(((t - p) ** 2).sum(1))) for p in c]
        if sorted(order) != list(range(len(t))):
            found[-1] = False
            continue
        m = np.zeros_like(c)
        m[order] = c
        objs.append(obj)
        imgs.append(m.astype(np.float32).reshape(-1, 1, 2))
        idx.append(k)
    if len(imgs) < 3:
        print(json.dumps({"found": found, "error": "too few boards found"}))
        return
    K0 = np.array(cam["K"], np.float64)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        objs, imgs, (w, h), None, None, flags=cv2.CALIB_THIN_PRISM_MODEL,
        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    dist = dist.reshape(-1)
    dt = truth_dist(cam["distortion"])
    # Distortion field: observed pixel minus its undistorted pixel.
    grid = np.array([[i * (w - 1) / 32.0, j * (h - 1) / 24.0] for j in range(25) for i in range(33)], np.float64)
    ue = cv2.undistortPoints(grid.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    ut = cv2.undistortPoints(grid.reshape(-1, 1, 2), K0, dt, P=K0).reshape(-1, 2)
    field = float(np.sqrt(((ue - ut) ** 2).sum(1).mean()))
    # Projection of the true board points through the estimate vs truth.
    s, n = 0.0, 0
    for j, k in enumerate(idx):
        p, _ = cv2.projectPoints(obj.astype(np.float64), rvecs[j], tvecs[j], K, dist)
        t = np.array(truth["centres_px"][k], np.float64)
        s += float(((p.reshape(-1, 2) - t) ** 2).sum())
        n += len(t)
    print(json.dumps({
        "opencv": cv2.__version__,
        "found": found,
        "reprojection_rms_px": float(rms),
        "K": K.tolist(),
        "dist": dist.tolist(),
        "fx_px": abs(K[0, 0] - K0[0, 0]), "fy_px": abs(K[1, 1] - K0[1, 1]),
        "cx_px": abs(K[0, 2] - K0[0, 2]), "cy_px": abs(K[1, 2] - K0[1, 2]),
        "distortion_field_rms_px": field,
        "projection_rms_px": (s / n) ** 0.5,
    }))


if __name__ == "__main__":
    main()
