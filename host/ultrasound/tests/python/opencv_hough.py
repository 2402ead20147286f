#!/usr/bin/env python3
"""OpenCV's HoughCircles (HOUGH_GRADIENT) on a folder of PNG frames: the
reference the navi-us tracker is compared with (host/tests/us_opencv.rs).

Prints one JSON object: {"opencv": version, "params": {...}, "frames":
[{"frame": i, "center_px": [u, v] | null, "radius_px": r | null}]}, the
strongest circle per frame (OpenCV sorts by accumulator votes).

Preprocessing (--preprocess):
  blur:   Gaussian smoothing, --sigma px (default; OpenCV's best here);
  thesis: the tracker's own first stages: threshold at the mean of the
          non-zero pixels (values above kept), then the Gaussian (worse for
          OpenCV: Canny then sees every thresholded speckle grain);
  none:   the frame as read.
Parameters (HOUGH_GRADIENT): dp=1 (full-resolution accumulator), minDist =
image diagonal (one circle per frame), param1 = Canny high threshold
(default 200, low = 100), param2 = accumulator threshold (default 15: low,
so a circle is found whenever one is there; the strongest is taken),
minRadius/maxRadius = floor/ceil of --radius-px. The defaults (blur, sigma
1.5, param1 200) are the best of a grid (preprocess x sigma 1..3 x param1
60..400) on a rendered sequence of seed 3, a seed the CI test does not use.
Needs: pip install opencv-python-headless numpy
"""
import argparse
import json
import math
import os
import sys

import cv2
import numpy as np


def preprocess(img, mode, sigma):
    img = img.astype(np.float32)
    if mode == "thesis":
        nz = img[img != 0]
        if nz.size:
            img = np.where(img > nz.mean(), img, 0.0).astype(np.float32)
    if mode in ("thesis", "blur"):
        k = 2 * int(math.ceil(3 * sigma)) + 1
        img = cv2.GaussianBlur(img, (k, k), sigma, borderType=cv2.BORDER_REPLICATE)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", required=True)
    ap.add_argument("--radius-px", required=True, help="R1,R2")
    ap.add_argument("--preprocess", default="blur", choices=["thesis", "blur", "none"])
    ap.add_argument("--sigma", type=float, default=1.5)
    ap.add_argument("--param1", type=float, default=200.0)
    ap.add_argument("--param2", type=float, default=15.0)
    a = ap.parse_args()
    r1, r2 = (float(x) for x in a.radius_px.split(","))
    files = sorted(f for f in os.listdir(a.images) if f.lower().endswith(".png"))
    out = []
    for i, name in enumerate(files):
        img = cv2.imread(os.path.join(a.images, name), cv2.IMREAD_GRAYSCALE)
        if img is None:
            print(f"cannot read {name}", file=sys.stderr)
            return 2
        pre = preprocess(img, a.preprocess, a.sigma)
        h, w = pre.shape
        circles = cv2.HoughCircles(
            pre,
            cv2.HOUGH_GRADIENT,
            dp=1,
            minDist=math.hypot(w, h),
            param1=a.param1,
            param2=a.param2,
            minRadius=int(math.floor(r1)),
            maxRadius=int(math.ceil(r2)),
        )
        if circles is None or len(circles[0]) == 0:
            out.append({"frame": i, "center_px": None, "radius_px": None})
        else:
            u, v, r = (float(x) for x in circles[0][0][:3])
            out.append({"frame": i, "center_px": [u, v], "radius_px": r})
    params = {
        "method": "HOUGH_GRADIENT",
        "dp": 1,
        "minDist": "image diagonal",
        "param1": a.param1,
        "param2": a.param2,
        "radius_px": [r1, r2],
        "preprocess": a.preprocess,
    }
    print(json.dumps({"opencv": cv2.__version__, "params": params, "frames": out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
