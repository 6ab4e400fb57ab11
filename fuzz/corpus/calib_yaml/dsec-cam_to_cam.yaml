intrinsics:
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
