# CPU smoke run of the controlled part (measured wall times: docs/studies.md): RotEst trained on freshly sampled
# noisy ground-truth keypoints of the non-symmetric YCB-V meshes, then RotEst and EPnP on the same held-out keypoints.
# The meshes are the BOP YCB-V models folder, a required field given on the command line:
#   yolopose-study-rotest-vs-epnp run smoke models_dir=/path/to/ycbv/models
out: runs/rotest_vs_epnp_smoke
bin_px: 2
max_binned_px: 20
controlled:
  depth_m: [0.5, 1.3]
  noise:
    sigma_max_px: 16
    outlier_fraction_max: 0.3
    outlier_radius_max_px: 80
  rotest:
    hidden_dim: 512
    layers: 4
    steps: 3000
    batch_size: 256
    threads: 1
    lr: 1.0e-3
  test_samples: 3000
  seed: 0
