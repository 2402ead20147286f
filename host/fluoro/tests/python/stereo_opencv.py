"""Peer check for navi-fluoro's two-view code: reads cameras and pixel pairs
(JSON on stdin), prints OpenCV's linear triangulation (cv2.triangulatePoints)
and decomposition (cv2.decomposeProjectionMatrix) as JSON on stdout."""
import json
import sys

import cv2
import numpy as np

data = json.load(sys.stdin)
pa = np.array(data["camera_a"], dtype=np.float64)
pb = np.array(data["camera_b"], dtype=np.float64)
ua = np.array(data["uv_a"], dtype=np.float64).T  # 2 x N
ub = np.array(data["uv_b"], dtype=np.float64).T
xh = cv2.triangulatePoints(pa, pb, ua, ub)  # 4 x N homogeneous
points = (xh[:3] / xh[3]).T.tolist()
decomp = []
for p in (pa, pb):
    k, r, c = cv2.decomposeProjectionMatrix(p)[:3]
    decomp.append({
        "K": (k / k[2, 2]).tolist(),
        "R": r.tolist(),
        "center": (c[:3, 0] / c[3, 0]).tolist(),
    })
json.dump({"points_mm": points, "decompositions": decomp, "opencv": cv2.__version__}, sys.stdout)
