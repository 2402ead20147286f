#!/usr/bin/env python3
"""Exports the real ultrasound frames of the PyPI package pydicom-data to
8-bit grey PNG, one folder per DICOM file, for host/tests/us_pydicom.rs.

Files are asked for by exact name (pydicom.data.get_testdata_file: a
wildcard lookup would try the network):
  US1_UNCR.dcm          RGB 640x480, one frame, no pixel spacing;
  gdcm-US-ALOKA-16.dcm  16-bit PALETTE COLOR 640x480, one frame, two
                        ultrasound regions with PhysicalDeltaX/Y (cm).
Colour is reduced to Rec. 601 luma; a 16-bit palette image goes through
its colour LUT first. The left region of the ALOKA frame is also written
cropped (that region alone, as the scanner's image). Each folder gets a
short sequence (the frame repeated --repeat times, so the tracker's
crop-and-track path runs too).

Prints one JSON object: {"sets": [{"name", "dir", "width", "height",
"pixel_mm" (from the DICOM, or null), "frames"}]}.
Needs: pip install pydicom pydicom-data numpy
"""
import argparse
import json
import os
import struct
import sys
import zlib

import numpy as np
import pydicom
from pydicom.data import get_testdata_file


def write_png8(path, grey):
    """Minimal grey 8-bit PNG writer (no PIL needed)."""
    h, w = grey.shape
    raw = b"".join(b"\x00" + grey[v].tobytes() for v in range(h))

    def chunk(tag, data):
        c = struct.pack(">I", len(data)) + tag + data
        return c + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n"
    png += chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6))
    png += chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


def to_grey(ds):
    arr = ds.pixel_array
    if ds.PhotometricInterpretation == "PALETTE COLOR":
        from pydicom.pixels import apply_color_lut

        arr = apply_color_lut(arr, ds)
    arr = arr.astype(np.float64)
    if arr.ndim == 3 and arr.shape[-1] == 3:
        arr = 0.299 * arr[..., 0] + 0.587 * arr[..., 1] + 0.114 * arr[..., 2]
    top = arr.max()
    if top > 255:
        arr = arr * (255.0 / top)
    return np.clip(np.rint(arr), 0, 255).astype(np.uint8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    sets = []

    def emit(name, grey, pixel_mm):
        d = os.path.join(a.out, name)
        os.makedirs(d, exist_ok=True)
        for k in range(a.repeat):
            write_png8(os.path.join(d, f"frame_{k:04}.png"), grey)
        sets.append(
            {
                "name": name,
                "dir": d,
                "width": int(grey.shape[1]),
                "height": int(grey.shape[0]),
                "pixel_mm": pixel_mm,
                "frames": a.repeat,
            }
        )

    for fname in ["US1_UNCR.dcm", "gdcm-US-ALOKA-16.dcm"]:
        path = get_testdata_file(fname)
        if path is None:
            print(f"{fname} not found: pip install pydicom-data", file=sys.stderr)
            return 2
        ds = pydicom.dcmread(path)
        grey = to_grey(ds)
        name = os.path.splitext(fname)[0]
        pixel_mm = None
        regions = ds.get("SequenceOfUltrasoundRegions")
        if regions:
            r = regions[0]
            pixel_mm = float(r.PhysicalDeltaX) * 10.0  # cm -> mm
            emit(name, grey, pixel_mm)
            crop = grey[r.RegionLocationMinY0 : r.RegionLocationMaxY1 + 1,
                        r.RegionLocationMinX0 : r.RegionLocationMaxX1 + 1]
            emit(name + "-region0", np.ascontiguousarray(crop), pixel_mm)
        else:
            emit(name, grey, pixel_mm)
    print(json.dumps({"pydicom": pydicom.__version__, "sets": sets}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
