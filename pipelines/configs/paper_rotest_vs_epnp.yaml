# The paper's scale (a GPU machine for the model part; documented, not run on the CPU). `model`: a YOLOPose checkpoint
# trained at 640 x 480 on YCB-V (yolopose train paper ...) and the imported YCB-V test shards, so keypoint errors are
# in the paper's pixels. `controlled`: the paper-size RotEst (6 layers x 1024, dropout 0.5) on 20x the smoke's samples.
# `models_dir` (the BOP YCB-V models folder) is required: add models_dir=/path/to/ycbv/models to the command.
out: runs/rotest_vs_epnp_paper
bin_px: 2
max_binned_px: 20
model:
  checkpoint: runs/paper/last.pt   # the model after the schedule: nothing is selected on test frames
  data_dir: data/ycbv_test
  score_threshold: 0.5
  batch_size: 16
  device: auto
controlled:
  rotest:
    hidden_dim: 1024
    layers: 6
    dropout: 0.5
    steps: 60000
    batch_size: 512
    lr: 1.0e-3
  test_samples: 20000
  seed: 0
