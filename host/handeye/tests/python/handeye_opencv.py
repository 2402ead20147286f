#!/usr/bin/env python3
"""OpenCV peer of navi-handeye: reads a `navi handeye` pose CSV, runs
cv2.calibrateRobotWorldHandEye (SHAH, LI) and cv2.calibrateHandEye (TSAI,
PARK, HORAUD, ANDREFF, DANIILIDIS) on it and prints one JSON object:
{"opencv": VERSION, "METHOD": {"base_in_ref": 4x4 | null, "tool_in_ee": 4x4}}.

Convention mapping (model tool_in_ref = base_in_ref * ee_in_base * tool_in_ee):
  robot-world: world = patient reference, camera = tool (marker), gripper =
    end-effector. R_world2cam = R(ref_in_tool) = R(tool_in_ref^-1),
    R_base2gripper = R(base_in_ee) = R(ee_in_base^-1); outputs
    base2world = base_in_ref and gripper2cam = ee_in_tool = tool_in_ee^-1.
  hand-eye (eye-in-hand): gripper2base = ee_in_base, target2cam =
    ref_in_tool (the reference is the fixed target seen by the "camera"),
    output cam2gripper = tool_in_ee (base_in_ref is not estimated).
Exit code 3 (and a message) when cv2 cannot be imported.
"""
import csv
import json
import sys

try:
    import numpy as np
    import cv2
except ImportError as e:  # the Rust test skips on this
    print(f"opencv missing: {e}", file=sys.stderr)
    sys.exit(3)


def quat_to_rot(w, x, y, z):
    n = (w * w + x * x + y * y + z * z) ** 0.5
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def hom(r, t):
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = np.asarray(t).reshape(3)
    return m


def main(path):
    rows = []
    with open(path) as f:
        lines = [l for l in f if l.strip() and not l.startswith("#")]
    for row in csv.DictReader(lines):
        v = {k: float(x) for k, x in row.items()}
        a = hom(quat_to_rot(v["tool_in_ref_qw"], v["tool_in_ref_qx"], v["tool_in_ref_qy"], v["tool_in_ref_qz"]),
                [v["tool_in_ref_x_mm"], v["tool_in_ref_y_mm"], v["tool_in_ref_z_mm"]])
        b = hom(quat_to_rot(v["ee_in_base_qw"], v["ee_in_base_qx"], v["ee_in_base_qy"], v["ee_in_base_qz"]),
                [v["ee_in_base_x_mm"], v["ee_in_base_y_mm"], v["ee_in_base_z_mm"]])
        rows.append((a, b))
    ref_in_tool = [np.linalg.inv(a) for a, _ in rows]
    base_in_ee = [np.linalg.inv(b) for _, b in rows]
    ee_in_base = [b for _, b in rows]
    out = {"opencv": cv2.__version__}
    for name, method in [("SHAH", cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH), ("LI", cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI)]:
        r_b2w, t_b2w, r_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
            [m[:3, :3].copy() for m in ref_in_tool], [m[:3, 3:4].copy() for m in ref_in_tool],
            [m[:3, :3].copy() for m in base_in_ee], [m[:3, 3:4].copy() for m in base_in_ee], method=method)
        out[name] = {"base_in_ref": hom(r_b2w, t_b2w).tolist(),
                     "tool_in_ee": np.linalg.inv(hom(r_g2c, t_g2c)).tolist()}
    for name, method in [("TSAI", cv2.CALIB_HAND_EYE_TSAI), ("PARK", cv2.CALIB_HAND_EYE_PARK),
                         ("HORAUD", cv2.CALIB_HAND_EYE_HORAUD), ("ANDREFF", cv2.CALIB_HAND_EYE_ANDREFF),
                         ("DANIILIDIS", cv2.CALIB_HAND_EYE_DANIILIDIS)]:
        r_c2g, t_c2g = cv2.calibrateHandEye(
            [m[:3, :3].copy() for m in ee_in_base], [m[:3, 3:4].copy() for m in ee_in_base],
            [m[:3, :3].copy() for m in ref_in_tool], [m[:3, 3:4].copy() for m in ref_in_tool], method=method)
        out[name] = {"base_in_ref": None, "tool_in_ee": hom(r_c2g, t_c2g).tolist()}
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])
