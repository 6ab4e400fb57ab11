cam0:
  camera_model: pinhole
  distortion_coeffs: [-0.048, 0.011, -0.026, 0.016]
  distortion_model: equidistant
  intrinsics: [226.38, 226.15, 173.64, 133.73]
  resolution: [346, 260]
  rostopic: /davis/left/image_raw
