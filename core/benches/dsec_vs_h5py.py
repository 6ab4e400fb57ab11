"""The h5py side of the DSEC comparison (issue 18), shared by `cargo bench -p evrecon-core
--bench events` (with EVRECON_H5PY_PYTHON set) and scripts/bench-dsec-vs-h5py.

  python dsec_vs_h5py.py tile SRC OUT REPEATS   # SRC's events tiled REPEATS times, DSEC's codec
  python dsec_vs_h5py.py read FILE              # all four columns read; prints "EVENTS SECONDS"

Needs h5py, hdf5plugin and numpy.
"""
import sys
import time

import h5py
import hdf5plugin
import numpy as np


def tile(src, out, reps):
    with h5py.File(src, "r") as f:
        x, y, p, t = (f["events"][k][:] for k in "xypt")
        t_offset = np.int64(f["t_offset"][()])
    span = int(t[-1]) + 1
    T = np.concatenate([t.astype(np.int64) + i * span for i in range(reps)]).astype(np.uint32)
    # Real DSEC files: Blosc zstd level 5 with byte shuffle, chunks of 65,536 rows.
    comp = hdf5plugin.Blosc(cname="zstd", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE)
    with h5py.File(out, "w") as f:
        g = f.create_group("events")
        for k, v in zip("xypt", (np.tile(x, reps), np.tile(y, reps), np.tile(p, reps), T)):
            g.create_dataset(k, data=v, chunks=(65536,), **comp)
        f.create_dataset("ms_to_idx", data=np.searchsorted(T, np.arange(0, int(T[-1]) // 1000 + 1) * 1000).astype(np.uint64))
        f.create_dataset("t_offset", data=t_offset)
    print(f"{out}: {len(T)} events")


def read(path):
    t0 = time.perf_counter()
    with h5py.File(path, "r") as f:
        n = len([f["events"][k][:] for k in "xypt"][3])
    print(n, f"{time.perf_counter() - t0:.4f}")


if __name__ == "__main__":
    if sys.argv[1] == "tile":
        tile(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    elif sys.argv[1] == "read":
        read(sys.argv[2])
    else:
        sys.exit(f"unknown command {sys.argv[1]!r}: tile or read")
