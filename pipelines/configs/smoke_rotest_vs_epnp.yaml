# CPU smoke run of the controlled part (about 5-10 minutes on 2 cores): RotEst trained on freshly sampled noisy
# ground-truth keypoints of the non-symmetric YCB-V meshes, then RotEst and EPnP on the same held-out keypoints.
out: runs/rotest_vs_epnp_smoke
models_dir: ../shared/ycbv/models_bop_textured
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
