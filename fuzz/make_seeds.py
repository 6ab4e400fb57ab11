"""Writes the seed inputs of the fuzz targets whose formats evrecon only reads (the others come
from `cargo run -p evrecon-fuzzing --example make_seeds`): prefixes of the shared recordings
and small files made with numpy / h5py / hdf5plugin. Deterministic. Run by scripts/fuzz-seeds.

    python fuzz/make_seeds.py SHARED_DIR
"""

import base64
import io
import json
import os
import struct
import sys

import h5py
import hdf5plugin
import numpy as np

SHARED = os.path.join(sys.argv[1], "data")
CORPUS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "corpus")


def put(target, name, data):
    os.makedirs(os.path.join(CORPUS, target), exist_ok=True)
    with open(os.path.join(CORPUS, target, name), "wb") as f:
        f.write(data)


def shared(rel, n=None):
    with open(os.path.join(SHARED, rel), "rb") as f:
        return f.read() if n is None else f.read(n)


def events(n=64, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, 200_000, n)).astype(np.int64)
    return rng.integers(0, 32, n), rng.integers(0, 24, n), t, rng.integers(0, 2, n)


def header_end(data):
    """The end of a Prophesee `%` text header."""
    end = 0
    while data.startswith(b"%", end):
        end = data.index(b"\n", end) + 1
    return end


def records(rel, record, n, extra=0):
    """The header and the first n records (of `record` bytes) of a shared file; `extra` bytes
    after the text header belong to it (.dat: event type and size)."""
    data = shared(rel)
    start = header_end(data) + extra
    return data[: start + record * n]


# Streams: the header and the first words / packets of real recordings.
put("evt3", "expelliarmus.raw", records("expelliarmus/evt3_sample.raw", 2, 1500))
put("evt2", "expelliarmus.raw", records("expelliarmus/evt2_sample.raw", 4, 800))
put("evt2", "faery.raw", records("faery/evt2.raw", 4, 800))
put("dat", "ncars.dat", records("tonic/sample_ncars.dat", 8, 200, extra=2))
# The AEDAT4 header, the IOHeader and the first two packets (events, IMU).
put("aedat4", "dvxplorer.aedat4", shared("tonic/sample.aedat4", 10682))
put("nmnist", "nmnist.bin", shared("tonic/sample_nmnist.bin", 500))
put("text", "ecd.txt", b"".join(shared("tub-rip-ecd-rotation/shapes_rotation/events.txt", 4096).splitlines(True)[:60]))
put("text", "geometry-header.csv", b"% geometry 32x24\nt,x,y,p\n100,1,2,1\n250,31,23,0\n900,5,5,1\n")
put("sniff", "evt3-expelliarmus.raw", records("expelliarmus/evt3_sample.raw", 2, 600))
put("sniff", "dat.dat", records("tonic/sample_ncars.dat", 8, 100, extra=2))
put("sniff", "aedat2.aedat", shared("tonic/sample_aedat_header.aedat"))
put("sniff", "text.txt", b"0.001 1 2 1\n0.002 3 4 0\n")

# AEDAT 2.0: the shared header plus DVS128 events (big-endian address, timestamp).
header = shared("tonic/sample_aedat_header.aedat")
x, y, t, p = events(32, 1)
body = b"".join(struct.pack(">II", (int(yy) << 8) | (int(xx) << 1) | int(pp), int(tt)) for xx, yy, tt, pp in zip(x, y, t, p))
put("aedat2", "dvs128.aedat", header + body)
put("aedat2", "header-only.aedat", header)

# Windows: events with gaps and a burst (text, as the windows target reads it).
put("windows", "gaps.txt", b"% geometry 16x16\n0 1 1 1\n1000 2 2 0\n900000 3 3 1\n900001 3 4 1\n2500000 1 1 0\n")
put("windows", "ecd.txt", b"".join(shared("tub-rip-ecd-rotation/boxes_rotation/events.txt", 2048).splitlines(True)[:30]))


def h5(build):
    bio = io.BytesIO()
    with h5py.File(bio, "w") as f:
        build(f)
    return bio.getvalue()


def dsec(compression):
    def build(f):
        x, y, t, p = events(100, 2)
        g = f.create_group("events")
        for k, v, dt in [("x", x, "u2"), ("y", y, "u2"), ("p", p, "u1"), ("t", t, "u4")]:
            g.create_dataset(k, data=v.astype(dt), chunks=(32,), **compression)
        f.create_dataset("ms_to_idx", data=np.searchsorted(t, np.arange(0, 201) * 1000).astype("u8"))
        f.create_dataset("t_offset", data=np.int64(1_000_000))
    return h5(build)


put("dsec", "blosc-zstd.h5", dsec(hdf5plugin.Blosc(cname="zstd", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE)))
put("dsec", "blosc-lz4.h5", dsec(hdf5plugin.Blosc(cname="lz4", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE)))
# Bit shuffle is not supported (DSEC uses byte shuffle): the reader must say so, not crash.
put("dsec", "blosc-bitshuffle.h5", dsec(hdf5plugin.Blosc(cname="lz4", clevel=5, shuffle=hdf5plugin.Blosc.BITSHUFFLE)))
put("dsec", "gzip.h5", dsec({"compression": "gzip"}))
put("dsec", "plain.h5", dsec({}))


def mvsec(f):
    x, y, t, p = events(80, 3)
    f.create_dataset("davis/left/events", data=np.stack([x, y, 1.5e9 + t / 1e6, np.where(p > 0, 1, -1)], 1).astype("f8"), chunks=(16, 4))


def monash(f):
    x, y, t, p = events(80, 4)
    g = f.create_group("events")
    g.create_dataset("xs", data=x.astype("i2"))
    g.create_dataset("ys", data=y.astype("i2"))
    g.create_dataset("ts", data=(t / 1e6).astype("f8"))
    g.create_dataset("ps", data=p.astype("i1"))
    g.attrs["sensor_resolution"] = np.array([24, 32])


put("mvsec", "davis.hdf5", h5(mvsec))
put("monash", "monash.h5", h5(monash))


def npy(a):
    bio = io.BytesIO()
    np.save(bio, a)
    return bio.getvalue()


def npz(compressed, **arrays):
    bio = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(bio, **arrays)
    return bio.getvalue()


x, y, t, p = events(50, 5)
structured = np.zeros(50, dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
structured["t"], structured["x"], structured["y"], structured["p"] = t, x, y, p
put("npy", "structured.npy", npy(structured))
put("npy", "n-by-4.npy", npy(np.stack([t / 1e6, x, y, p], 1).astype("<f8")))
put("npz", "members.npz", npz(False, x=x.astype("u2"), y=y.astype("u2"), t=t, p=p.astype("u1")))
put("npz", "compressed.npz", npz(True, x=x.astype("u2"), y=y.astype("u2"), t=t, p=p.astype("u1")))
put("npz", "structured.npz", npz(False, events=structured))

# The VGGT demo's predictions.npz: two frames of 6 x 8.
S, H, W = 2, 6, 8
rng = np.random.default_rng(6)
extrinsic = np.tile(np.eye(4)[:3], (S, 1, 1)).astype("f4")
extrinsic[1, 0, 3] = -0.1
intrinsic = np.tile(np.array([[7, 0, 3.5], [0, 7, 2.5], [0, 0, 1]], "f4"), (S, 1, 1))
put("vggt_npz", "two-frames.npz", npz(False,
    depth=(1 + rng.random((S, H, W, 1))).astype("f4"), depth_conf=(1 + rng.random((S, H, W))).astype("f4"),
    extrinsic=extrinsic, intrinsic=intrinsic, world_points=rng.random((S, H, W, 3)).astype("f4"),
    world_points_conf=(1 + rng.random((S, H, W))).astype("f4"), images=rng.random((S, 3, H, W)).astype("f4"),
    pose_enc=rng.random((S, 9)).astype("f4")))

# Calibration files as the datasets ship them.
put("calib_txt", "ecd-shapes.txt", shared("tub-rip-ecd-rotation/shapes_rotation/calib.txt"))
put("calib_txt", "slider.txt", shared("evlib-slider_depth/calib.txt"))
put("calib_txt", "pinhole-only.txt", b"199.0 199.0 132.0 110.0\n")
put("calib_yaml", "dsec-cam_to_cam.yaml", b"""intrinsics:
  cam0:
    camera_matrix: [553.47, 553.27, 317.98, 216.39]
    distortion_coeffs: [-0.0917, 0.1892, 0.0011, -0.0005]
    distortion_model: plumb_bob
    resolution: [640, 480]
  cam1:
    camera_matrix: [1150.8, 1150.8, 724.4, 569.1]
    resolution: [1440, 1080]
extrinsics:
  T_10: [[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
""")
put("calib_yaml", "kalibr-camchain.yaml", b"""cam0:
  camera_model: pinhole
  distortion_coeffs: [-0.048, 0.011, -0.026, 0.016]
  distortion_model: equidistant
  intrinsics: [226.38, 226.15, 173.64, 133.73]
  resolution: [346, 260]
  rostopic: /davis/left/image_raw
""")

# A glTF with its buffer in a data URI (one triangle).
positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "f4").tobytes()
indices = np.array([0, 1, 2], "u2").tobytes() + b"\0\0"
buf = positions + indices
gltf = {
    "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
    "nodes": [{"mesh": 0, "translation": [0, 0, 1]}],
    "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
    "buffers": [{"byteLength": len(buf), "uri": "data:application/octet-stream;base64," + base64.b64encode(buf).decode()}],
    "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 6}],
    "accessors": [
        {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
        {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"},
    ],
}
put("mesh_gltf", "triangle.gltf", json.dumps(gltf, indent=1).encode())


# A PyTorch state dict and a training checkpoint (.pt) without torch, by the writer the .pt
# loader's tests use.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "core", "model", "tests", "support"))
from safetensors_to_pt import write_pt  # noqa: E402


def torch_pt(tensors, **kw):
    out = os.path.join(CORPUS, ".pt-scratch")
    write_pt(out, [(name, a.shape, a.astype("<f4").tobytes()) for name, a in tensors.items()], **kw)
    data = open(out, "rb").read()
    os.remove(out)
    return data


two = {"camera_head.token": np.arange(6, dtype="f4").reshape(2, 3), "aggregator.camera_token": np.ones(4, "f4")}
put("weights_pt", "two-tensors.pt", torch_pt(two))
put("weights_pt", "checkpoint-ddp.pt", torch_pt(two, wrap="model", prefix="module."))
print("seeds written under", CORPUS)
