#!/usr/bin/env python3
"""Talks to a Navi-Robot chain master (real or `navi sim`) with pyserial,
using only raw bytes and its own COBS / CRC-32 / postcard decoding, so the
device is checked by a client the project did not write.

usage: hello_golden.py PORT HELLO_HEX GOLDEN_REPLY_HEX

1. Self-check: decodes GOLDEN_REPLY_HEX (the protocol crate's golden
   `hello_reply` frame) and asserts its known field values.
2. Writes HELLO_HEX (the golden `hello` frame, seq 1) to PORT.
3. Reads for up to 2 s, decodes every frame and prints one JSON object:
   {"hello_reply": {...} or null, "telemetry": N, "bad_frames": M, "other": K}
"""

import json
import sys
import time
import zlib

import serial  # pyserial


def cobs_decode(data: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(data):
        code = data[i]
        if code == 0:
            raise ValueError("zero byte inside a COBS frame")
        block = data[i + 1 : i + code]
        if len(block) != code - 1:
            raise ValueError("COBS block runs past the frame")
        out += block
        i += code
        if code != 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


def varint(buf: bytes, pos: int):
    value, shift = 0, 0
    while True:
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7


def decode(frame: bytes):
    """frame without the 0x00 delimiter -> (version, seq, variant, body, pos)."""
    raw = cobs_decode(frame)
    if len(raw) < 3 + 4:
        raise ValueError("truncated")
    payload, crc = raw[:-4], int.from_bytes(raw[-4:], "little")
    if zlib.crc32(payload) != crc:
        raise ValueError("bad CRC")
    version = payload[0]
    seq, pos = varint(payload, 1)
    variant, pos = varint(payload, pos)
    return version, seq, variant, payload, pos


def hello_reply(payload: bytes, pos: int) -> dict:
    reply_to, pos = varint(payload, pos)
    protocol_version = payload[pos]
    pos += 1
    build, pos = varint(payload, pos)
    joint_count = payload[pos]
    pos += 1
    bus_hz, pos = varint(payload, pos)
    if pos != len(payload):
        raise ValueError("trailing bytes after HelloReply")
    return {
        "reply_to": reply_to,
        "protocol_version": protocol_version,
        "firmware_build_id": build,
        "joint_count": joint_count,
        "bus_clock_hz": bus_hz,
    }


def main() -> int:
    port, hello_hex, golden_hex = sys.argv[1], sys.argv[2], sys.argv[3]
    golden = bytes.fromhex(golden_hex)
    assert golden[-1] == 0, "golden frame ends with the delimiter"
    version, seq, variant, payload, pos = decode(golden[:-1])
    expect = {
        "reply_to": 1,
        "protocol_version": 1,
        "firmware_build_id": 0x01020304,
        "joint_count": 6,
        "bus_clock_hz": 400000,
    }
    got = hello_reply(payload, pos)
    assert (version, seq, variant) == (1, 1, 0) and got == expect, (version, seq, variant, got)

    result = {"hello_reply": None, "telemetry": 0, "bad_frames": 0, "other": 0}
    with serial.Serial(port, 921600, timeout=0.05) as link:
        link.write(bytes.fromhex(hello_hex))
        link.flush()
        buf = bytearray()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            buf += link.read(4096)
            while b"\x00" in buf:
                i = buf.index(b"\x00")
                frame, buf = bytes(buf[:i]), buf[i + 1 :]
                if not frame:
                    continue
                try:
                    version, seq, variant, payload, pos = decode(frame)
                except (ValueError, IndexError):
                    result["bad_frames"] += 1
                    continue
                if variant == 0:
                    result["hello_reply"] = hello_reply(payload, pos)
                    result["hello_reply"]["header_version"] = version
                elif variant == 5:
                    result["telemetry"] += 1
                else:
                    result["other"] += 1
            if result["hello_reply"] and result["telemetry"] >= 50:
                break
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
