"""Open3D on the frames the fusion bench wrote (a depth folder: depth/NNNNNN.npy in metres,
poses.txt in TUM world-from-camera, intrinsics.toml), timing the two stages the bench
compares: back-projection of every frame + 2 cm voxel down-sampling, and ScalableTSDFVolume
integration (2 cm voxels, 8 cm truncation) + triangle-mesh extraction. Prints one JSON line.

    python open3d_fusion.py DIR      (OMP_NUM_THREADS sets Open3D's threads)
"""

import json
import pathlib
import sys
import time

import numpy as np
import open3d as o3d

folder = pathlib.Path(sys.argv[1])
k = {}
for line in (folder / "intrinsics.toml").read_text().splitlines():
    if " = " in line and not line.startswith("model"):
        name, value = line.split(" = ")
        k[name] = float(value)
width, height = int(k["width"]), int(k["height"])
intrinsic = o3d.camera.PinholeCameraIntrinsic(width, height, k["fx"], k["fy"], k["cx"], k["cy"])


def cam_from_world(row):
    t, (x, y, z, w) = row[1:4], row[4:8]
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = r.T
    m[:3, 3] = -r.T @ t
    return m


poses = [cam_from_world(row) for row in np.loadtxt(folder / "poses.txt")]
files = sorted((folder / "depth").glob("*.npy"))
# Loading is not timed (the bench's frames are in memory too).
depths = [o3d.geometry.Image(np.ascontiguousarray(np.load(f).astype(np.float32))) for f in files]
gray = o3d.geometry.Image(np.full((height, width, 3), 128, np.uint8))

t = time.perf_counter()
cloud = o3d.geometry.PointCloud()
for depth, pose in zip(depths, poses):
    cloud += o3d.geometry.PointCloud.create_from_depth_image(depth, intrinsic, pose, depth_scale=1.0, depth_trunc=1000.0)
down = cloud.voxel_down_sample(0.02)
voxel_s = time.perf_counter() - t

t = time.perf_counter()
volume = o3d.pipelines.integration.ScalableTSDFVolume(
    voxel_length=0.02, sdf_trunc=0.08, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
for depth, pose in zip(depths, poses):
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        gray, depth, depth_scale=1.0, depth_trunc=1000.0, convert_rgb_to_intensity=False)
    volume.integrate(rgbd, intrinsic, pose)
integrate_s = time.perf_counter() - t
mesh = volume.extract_triangle_mesh()
tsdf_s = time.perf_counter() - t

print(json.dumps({
    "open3d": o3d.__version__, "frames": len(files), "voxel_s": voxel_s, "points": len(down.points),
    "tsdf_s": tsdf_s, "integrate_s": integrate_s, "triangles": len(mesh.triangles),
}))
