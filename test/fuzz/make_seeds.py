#!/usr/bin/python3
"""Writes the seed corpus of the fuzz targets into test/fuzz/corpus/ (committed; small).

    python test/fuzz/make_seeds.py [--model M.json ...]

cloud_conversion and params seeds are built here (the byte layouts of fuzz_cloud_conversion.cpp
and fuzz_params.cpp). model_loader seeds are exported models: each --model M.json (with its
.safetensors beside it) becomes "json NUL safetensors", the json compacted and pointing at
m.safetensors. The committed ones are untrained micro models:

    python training/train.py init --config test/fuzz/micro_config.json --out /tmp/micro/micro.json
    python training/train.py init --config test/fuzz/micro2_config.json --out /tmp/micro2/micro2.json
"""
import argparse
import json
import struct
from pathlib import Path

CORPUS = Path(__file__).resolve().parent / "corpus"
FLOAT32, FLOAT64, UINT32, UINT16, UINT8 = 7, 8, 6, 4, 2
NAMES = {"x": 0, "y": 1, "z": 2, "intensity": 3, "reflectivity": 4, "ring": 5, "time": 8, "t": 9, "timestamp": 10}
STAMP = 1000.0  # the fuzz target's header.stamp


def cloud(width, height, point_step, fields, values, row_padding=0, intensity_choice=0, scale=1.0,
          bigendian=0):
    """fields: (name, offset, datatype); values(k, name) -> number."""
    row_step = width * point_step + row_padding
    head = struct.pack("<IIIIBBBf", width, height, point_step, row_step, bigendian, len(fields),
                       intensity_choice, scale)
    for name, offset, datatype in fields:
        head += struct.pack("<BIBI", NAMES[name], offset, datatype, 1)
    fmt = {FLOAT32: "<f", FLOAT64: "<d", UINT32: "<I", UINT16: "<H", UINT8: "<B"}
    data = bytearray()
    for r in range(height):
        for c in range(width):
            point = bytearray(point_step)
            for name, offset, datatype in fields:
                raw = struct.pack(fmt[datatype], values(r * width + c, name))
                point[offset:offset + len(raw)] = raw
            data += point
        data += bytes(row_padding)
    return head + bytes(data)


def xyzi(k, name):
    return {"x": k, "y": 10 + k, "z": -k, "intensity": 0.1 * k}.get(name, 3 * k)


def cloud_seeds():
    f32 = [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32)]
    f64 = [("x", 0, FLOAT64), ("y", 8, FLOAT64), ("z", 16, FLOAT64), ("ring", 24, UINT16),
           ("intensity", 26, UINT8)]
    return {
        "packed_xyzi": cloud(4, 1, 16, f32, xyzi),
        "organised_float64_padded": cloud(3, 2, 32, f64, lambda k, n: 200 + k if n == "intensity" else xyzi(k, n),
                                          row_padding=4, scale=0.5),
        "huge_intensity": cloud(3, 1, 16, f32, lambda k, n: 3e38 if n == "intensity" else xyzi(k, n)),
        "no_intensity": cloud(2, 1, 12, f32[:3], xyzi, intensity_choice=1),
        # Per-point times (~deskew): Velodyne float32 s relative, Ouster uint32 ns, Hesai float64 absolute.
        "velodyne_time": cloud(6, 1, 20, f32 + [("time", 16, FLOAT32)],
                               lambda k, n: -0.1 + 0.02 * k if n == "time" else xyzi(k, n)),
        "ouster_t": cloud(6, 1, 20, f32 + [("t", 16, UINT32)],
                          lambda k, n: 20_000_000 * k if n == "t" else xyzi(k, n)),
        "hesai_timestamp": cloud(6, 1, 24, f32 + [("timestamp", 16, FLOAT64)],
                                 lambda k, n: STAMP + 0.02 * k if n == "timestamp" else xyzi(k, n)),
        "claims_2e40_points": struct.pack("<IIIIBBBf", 1 << 20, 1 << 20, 16, 16 << 20, 0, 4, 0, 1.0) +
        b"".join(struct.pack("<BIBI", NAMES[n], o, d, 1) for n, o, d in f32) + bytes(16),
    }


def param(name_id, kind, payload=b""):
    return bytes([name_id, kind]) + payload


def params_seeds():
    d = lambda v: struct.pack("<d", v)
    i = lambda v: struct.pack("<i", v)
    s = lambda v: bytes([len(v)]) + v.encode()
    # name ids: index into fuzz_params.cpp's kNames; kinds: 0 double, 1 int, 2 bool, 3 string.
    return {
        "every_default": bytes([0]) + bytes([3]) + s("/m.json"),
        "node_options": param(15, 3, s("/odom")) + param(17, 0, d(0.00392)) + param(18, 0, d(0.0)) +
        param(19, 0, d(1.0)) + param(20, 0, d(0.5)) + param(21, 1, i(5)) + param(22, 0, d(1.0)),
        "thresholds": param(4, 0, d(0.6)) + param(7, 1, i(5)) + param(10, 0, d(0.03)) + param(14, 0, d(0.5)) +
        param(3, 2, b"\x01") + param(1, 1, i(10)),
        "diagnostic_period_1e10": param(22, 0, d(1e10)),
        "diagnostic_period_1e-7": param(22, 0, d(1e-7)),
    }


def model_seed(json_path: Path) -> bytes:
    header = json.loads(json_path.read_text())
    weights = (json_path.parent / header["safetensors"]).read_bytes()
    header["safetensors"] = "m.safetensors"
    return json.dumps(header, separators=(",", ":")).encode() + b"\0" + weights


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", action="append", default=[], type=Path)
    args = p.parse_args()
    for target, seeds in (("cloud_conversion", cloud_seeds()), ("params", params_seeds())):
        (CORPUS / target).mkdir(parents=True, exist_ok=True)
        for name, data in seeds.items():
            (CORPUS / target / name).write_bytes(data)
    for model in args.model:
        (CORPUS / "model_loader").mkdir(parents=True, exist_ok=True)
        (CORPUS / "model_loader" / model.stem).write_bytes(model_seed(model))


if __name__ == "__main__":
    main()
