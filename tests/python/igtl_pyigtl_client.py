"""pyigtl (PyPI) as a client of `navi igtl serve`: software nobody here wrote.

Checks, against a running bridge on an emulated arm:
1. NeedleToRobot transforms match `navi fk` at the angles of the JointAngles
   STRING with the same timestamp;
2. a POINT message with Entry and Target gets the Plan STRING;
3. garbage on other connections (bad version, bad CRC, random bytes) is
   refused and counted, and this client keeps receiving the stream.
With --registration REG.json (the bridge runs with the same file):
NeedleToImage equals ras_from_lps @ inv(rcs_from_ct) @ fk(q) at the angles of
the same timestamp (computed here with numpy from `navi fk`), and the
Entry/Target points are sent in RAS image coordinates.
Usage: python3 igtl_pyigtl_client.py --port PORT --navi PATH_TO_NAVI [--registration REG.json]
Prints one line per check and `N passed, N failed` last; exits 1 on failure.
"""
import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pyigtl

ap = argparse.ArgumentParser()
ap.add_argument("--port", type=int, required=True)
ap.add_argument("--navi", required=True)
ap.add_argument("--registration")
args = ap.parse_args()
RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
rcs_from_ct = None
if args.registration:
    with open(args.registration) as f:
        rcs_from_ct = np.array(json.load(f)["fixed_from_moving"])

passed = 0
failed = 0


def check(name, ok, detail=""):
    global passed, failed
    if ok:
        passed += 1
        print(f"ok   {name}")
    else:
        failed += 1
        print(f"FAIL {name}: {detail}")


def pose_pair(client, timeout=10.0):
    """(angles, 4x4 matrix) of a JointAngles/NeedleToRobot pair with one timestamp."""
    deadline = time.time() + timeout
    latest = {}
    while time.time() < deadline:
        for m in client.get_latest_messages():
            latest[m.device_name] = m
        a, t = latest.get("JointAngles"), latest.get("NeedleToRobot")
        if a is not None and t is not None and a.timestamp == t.timestamp:
            words = a.string.split()
            assert words[0] == "q_rad", a.string
            return [float(w) for w in words[1:]], np.array(t.matrix)
        time.sleep(0.005)
    raise TimeoutError("no JointAngles/NeedleToRobot pair")


def fk(q):
    out = subprocess.run([args.navi, "fk", "--json", "--q-rad", ",".join(repr(x) for x in q)],
                         check=True, capture_output=True, text=True).stdout
    v = json.loads(out)
    m = np.eye(4)
    m[:3, :3] = np.array(v["rotation"])
    m[:3, 3] = np.array(v["position_mm"])
    return m


def stats(client):
    client.send_message(pyigtl.StringMessage("STATS", device_name="Command"))
    deadline = time.time() + 10
    while time.time() < deadline:
        r = client.wait_for_message("Reply", timeout=1)
        if r is not None and r.string.startswith("stats "):
            return dict(w.split("=") for w in r.string.split()[1:])
    raise TimeoutError("no stats reply")


client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=args.port)

# 1. The stream matches navi fk.
q, m = pose_pair(client)
expected = fk(q)
check("NeedleToRobot matches navi fk at the JointAngles",
      np.allclose(m[:3, :3], expected[:3, :3], atol=1e-5) and np.allclose(m[:3, 3], expected[:3, 3], atol=1e-2),
      f"\n{m}\nvs\n{expected}")

if rcs_from_ct is not None:
    deadline = time.time() + 10
    latest, pair = {}, None
    while pair is None and time.time() < deadline:
        for msg in client.get_latest_messages():
            latest[msg.device_name] = msg
        a, img = latest.get("JointAngles"), latest.get("NeedleToImage")
        if a is not None and img is not None and a.timestamp == img.timestamp:
            pair = ([float(w) for w in a.string.split()[1:]], np.array(img.matrix))
        time.sleep(0.005)
    check("NeedleToImage streams with a registration", pair is not None, "no NeedleToImage")
    if pair is not None:
        expected = RAS_FROM_LPS @ np.linalg.inv(rcs_from_ct) @ fk(pair[0])
        check("NeedleToImage = ras_from_lps inv(rcs_from_ct) fk(q)",
              np.allclose(pair[1][:3, :3], expected[:3, :3], atol=1e-5)
              and np.allclose(pair[1][:3, 3], expected[:3, 3], atol=1e-2), f"\n{pair[1]}\nvs\n{expected}")


def to_sent(p):
    """Robot point as the client sends it: RAS image coordinates with a registration."""
    if rcs_from_ct is None:
        return p
    return list((RAS_FROM_LPS @ np.linalg.inv(rcs_from_ct) @ np.array([*p, 1.0]))[:3])


# 2. Entry/Target -> Plan.
entry, target = [1805.0, 5.0, 65.0], [1847.4, 5.0, 107.4]
client.send_message(pyigtl.PointMessage(positions=[to_sent(entry), to_sent(target)],
                                        names=["Entry", "Target"], device_name="Points"))
plan = client.wait_for_message("Plan", timeout=10)
check("Entry/Target POINT gets a Plan STRING", plan is not None and plan.string.startswith("plan-"),
      plan.string if plan else "no Plan message")
if plan is not None and plan.string.startswith("plan-"):
    fields = dict(w.split("=") for w in plan.string.split()[1:])
    check("the plan names the frame of the points",
          fields["frame"] == ("robot" if rcs_from_ct is None else "image_ras"), plan.string)
    qp = [float(x) for x in fields["q_rad"].split(",")]
    tip = fk(qp)[:3, 3]
    check("the plan puts the needle tip at the entry point", np.allclose(tip, entry, atol=1e-2), f"{tip}")
    check("the plan depth is |Entry Target|",
          abs(float(fields["depth_mm"]) - np.linalg.norm(np.subtract(target, entry))) < 1e-2, plan.string)

# 3. Garbage on other connections.
before = stats(client)


def raw(data):
    s = socket.create_connection(("127.0.0.1", args.port), timeout=5)
    s.sendall(data)
    time.sleep(0.2)
    s.close()


raw(b"\x00\x09" + os.urandom(56))  # a header with version 9: closed
msg = pyigtl.StringMessage("ESTOP", device_name="Command").pack()
raw(msg[:-1] + bytes([msg[-1] ^ 0xFF]))  # an ESTOP whose CRC is wrong: refused, no E-stop
raw(os.urandom(4000))
after = stats(client)
check("garbage is counted as bad input",
      int(after["bad_input"]) >= int(before["bad_input"]) + 2, f"{before} -> {after}")
check("a corrupted ESTOP is not obeyed", after["estops"] == before["estops"], f"{after}")
q2, m2 = pose_pair(client)
check("the stream survives the garbage and nothing moved",
      np.allclose(q, q2, atol=1e-3) and np.allclose(m2, fk(q2), atol=1e-2), f"{q} -> {q2}")

client.stop()
print(f"{passed} passed, {failed} failed")
sys.exit(1 if failed else 0)
