#!/usr/bin/env python3
"""ur-rtde (PyPI `ur_rtde`, import `rtde_receive`) as a foreign RTDE client
of `navi ur5 sim`: RTDEReceiveInterface on 127.0.0.1 (port 30004, fixed in
ur-rtde), a movej sent as URScript to --script-port, getActualQ() checked
against the commanded joints. Prints `N passed, M failed`."""
import argparse
import math
import socket
import sys
import time

import rtde_receive

ap = argparse.ArgumentParser()
ap.add_argument("--script-port", type=int, required=True)
args = ap.parse_args()

passed = failed = 0


def check(name, ok, detail=""):
    global passed, failed
    if ok:
        passed += 1
        print(f"ok   {name}")
    else:
        failed += 1
        print(f"FAIL {name} {detail}")


r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
check("connected", r.isConnected())
q0 = r.getActualQ()
check("actual_q has 6 values", len(q0) == 6, q0)
check("robot mode running (7)", r.getRobotMode() == 7, r.getRobotMode())
check("safety mode normal (1)", r.getSafetyMode() == 1, r.getSafetyMode())
t0 = r.getTimestamp()
time.sleep(0.2)
check("timestamp advances", r.getTimestamp() > t0, (t0, r.getTimestamp()))

goal = [0.4, -1.3, 1.2, -1.5, -1.4, 0.3]
with socket.create_connection(("127.0.0.1", args.script_port), timeout=3) as s:
    s.sendall(("movej([%s], a=3.0, v=1.5)\n" % ",".join(repr(v) for v in goal)).encode())
    deadline = time.time() + 10
    q = r.getActualQ()
    while time.time() < deadline:
        q = r.getActualQ()
        if max(abs(a - b) for a, b in zip(q, goal)) < 1e-5 and max(abs(v) for v in r.getActualQd()) < 1e-9:
            break
        time.sleep(0.02)
check("getActualQ reaches the movej target", max(abs(a - b) for a, b in zip(q, goal)) < 1e-5, q)
pose = r.getActualTCPPose()
check("TCP pose finite", len(pose) == 6 and all(math.isfinite(v) for v in pose), pose)
r.disconnect()
print(f"{passed} passed, {failed} failed")
sys.exit(0 if failed == 0 else 1)
