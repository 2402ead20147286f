"""Prints OpenIGTLink header-version-2 golden vectors (extended header and
metadata) packed by pyigtl, the second foreign reference of the navi codec
(the Debian C++ library 1.11 only packs header version 1).
Run: python3 tests/python/igtl_golden_v2.py > tests/igtl/vectors_pyigtl_v2.txt
"""
import numpy as np
import pyigtl

def emit(name, msg):
    msg.header_version = 2
    msg.message_id = 7
    msg.timestamp = 1700000000.5
    print(name, msg.pack().hex())

m = pyigtl.TransformMessage(np.array([[0, -1, 0, 10.5], [1, 0, 0, -20.25], [0, 0, 1, 300.125], [0, 0, 0, 1]]), device_name="NeedleToRobot")
m.metadata = {"Frame": "Robot", "Unit": "mm"}
emit("TRANSFORM", m)
m = pyigtl.StringMessage("EXECUTE plan-1", device_name="Command")
m.metadata = {"Plan": "plan-1"}
emit("STRING", m)
m = pyigtl.StringMessage("no metadata", device_name="Text")
emit("STRING_EMPTY_META", m)
