"""Writes a PyTorch-format state dict (.pt: a zip of data.pkl + data/<key>, as torch.save
makes it) from a safetensors file, with the Python standard library only, so the .pt loader
can be tested without installing torch. The pickle names the same globals torch.save does
(collections.OrderedDict, torch._utils._rebuild_tensor_v2, torch.FloatStorage); the modules
are stand-ins registered for the pickler only.

usage: python3 safetensors_to_pt.py IN.safetensors OUT.pt [--wrap KEY] [--prefix module.]
"""
import collections
import json
import pickle
import struct
import sys
import types
import zipfile

torch = types.ModuleType("torch")
torch_utils = types.ModuleType("torch._utils")
sys.modules["torch"] = torch
sys.modules["torch._utils"] = torch_utils


def _rebuild_tensor_v2(*args):
    raise RuntimeError("stand-in only")


_rebuild_tensor_v2.__module__ = "torch._utils"
torch_utils._rebuild_tensor_v2 = _rebuild_tensor_v2


class FloatStorage:
    pass


FloatStorage.__module__ = "torch"
torch.FloatStorage = FloatStorage


class Storage:
    def __init__(self, key, numel):
        self.key, self.numel = key, numel


class Tensor:
    def __init__(self, storage, shape):
        self.storage, self.shape = storage, shape

    def __reduce__(self):
        stride, acc = [], 1
        for d in reversed(self.shape):
            stride.insert(0, acc)
            acc *= d
        return (_rebuild_tensor_v2, (self.storage, 0, tuple(self.shape), tuple(stride), False, collections.OrderedDict()))


class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", FloatStorage, obj.key, "cpu", obj.numel)
        return None


def write_pt(dst, tensors, wrap=None, prefix=""):
    """Writes `tensors` ([(name, shape, little-endian f32 bytes)]) as torch.save writes a state
    dict; with `wrap`, as training code saves a checkpoint (`torch.save({wrap: state_dict,
    "epoch": 3})`); `prefix` goes before every key (DDP's `module.`)."""
    state = collections.OrderedDict()
    blobs = {}
    for i, (name, shape, data) in enumerate(tensors):
        key = str(i)
        blobs[key] = data
        state[prefix + name] = Tensor(Storage(key, len(data) // 4), list(shape))
    obj = state if wrap is None else {wrap: state, "epoch": 3}
    # Fixed member dates: the same tensors give the same bytes.
    def member(name):
        return zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))

    with zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as z:
        import io

        buf = io.BytesIO()
        Pickler(buf, protocol=2).dump(obj)
        z.writestr(member("archive/data.pkl"), buf.getvalue())
        for key, data in blobs.items():
            z.writestr(member(f"archive/data/{key}"), data)
        z.writestr(member("archive/version"), "3\n")


def main(src, dst, wrap=None, prefix=""):
    raw = open(src, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    body = raw[8 + n :]
    tensors = []
    for name, info in sorted((k, v) for k, v in header.items() if k != "__metadata__"):
        if info["dtype"] != "F32":
            raise SystemExit(f"{name}: only F32 tensors are converted, got {info['dtype']}")
        a, b = info["data_offsets"]
        tensors.append((name, info["shape"], body[a:b]))
    write_pt(dst, tensors, wrap, prefix)


if __name__ == "__main__":
    args = sys.argv[1:]
    options = {"--wrap": None, "--prefix": ""}
    for flag in list(options):
        if flag in args:
            i = args.index(flag)
            options[flag] = args[i + 1]
            del args[i : i + 2]
    main(args[0], args[1], options["--wrap"], options["--prefix"])
