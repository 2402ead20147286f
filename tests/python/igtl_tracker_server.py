"""pyigtl (PyPI) as a tracker server for `navi igtl track`: PlusServer's
convention, one TRANSFORM per tool per frame.

Prints `port N` once listening (port 0 = any free port), waits for one
client, sends a fixed sequence and closes. The sequence (the Rust test
igtl_pyigtl.rs checks what comes out of `navi igtl track`):
  1. MarkerToTracker  t=1000.25  A      (taken)
  2. PatientToTracker t=1000.25  B      (taken)
  3. ProbeToTracker   t=1000.25  A      (ignored: not in --names)
  4. STRING "hello"                     (ignored: not a TRANSFORM)
  5. MarkerToTracker  t=1000.30  2*A    (refused: not rigid)
  6. MarkerToTracker  t=1000.50  v2 metadata TransformStatus=INVALID (taken, valid=0)
  7. PatientToTracker t=1000.75  C      (taken)
  8. MarkerToTracker  t=999.0    A      (refused: older than the last sample)
Entries of A, B, C are exactly representable in float32.
Usage: python3 igtl_tracker_server.py [--port 0]
"""
import argparse
import sys
import time

import numpy as np
import pyigtl

ap = argparse.ArgumentParser()
ap.add_argument("--port", type=int, default=0)
args = ap.parse_args()

A = np.array([[0.0, -1.0, 0.0, 12.5], [1.0, 0.0, 0.0, -30.25], [0.0, 0.0, 1.0, 1500.125], [0, 0, 0, 1]])
B = np.array([[1.0, 0.0, 0.0, -100.0], [0.0, 0.0, -1.0, 0.5], [0.0, 1.0, 0.0, 2000.0], [0, 0, 0, 1]])
C = np.array([[0.6, 0.0, 0.8, 1.0], [0.0, 1.0, 0.0, 2.0], [-0.8, 0.0, 0.6, 3.0], [0, 0, 0, 1]])
# 0.6 and 0.8 are not exact in float32: C checks rounding, not exactness.

server = pyigtl.OpenIGTLinkServer(port=args.port, local_server=True)
print(f"port {server.server_address[1]}", flush=True)
deadline = time.time() + 30
while not server.is_connected():
    if time.time() > deadline:
        print("no client within 30 s", flush=True)
        server.stop()
        sys.exit(1)
    time.sleep(0.01)


def tf(name, m, t):
    return pyigtl.TransformMessage(m, timestamp=t, device_name=name)


invalid = tf("MarkerToTracker", A, 1000.5)
invalid.header_version = 2
invalid.metadata = {"TransformStatus": "INVALID"}
scaled = A.copy()
scaled[:3, :3] *= 2.0
for m in [
    tf("MarkerToTracker", A, 1000.25),
    tf("PatientToTracker", B, 1000.25),
    tf("ProbeToTracker", A, 1000.25),
    pyigtl.StringMessage("hello", timestamp=1000.25, device_name="Text"),
    tf("MarkerToTracker", scaled, 1000.3),
    invalid,
    tf("PatientToTracker", C, 1000.75),
    tf("MarkerToTracker", A, 999.0),
]:
    server.send_message(m, wait=True)
time.sleep(1.0)
print("sent 8", flush=True)
server.stop()
