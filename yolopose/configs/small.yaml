# The small test model: ResNet18 from scratch, 96 x 128 input, 2 + 2 transformer layers with d = 64, a small RotEst.
# Used by the tests and the GPU benchmark's CPU smoke mode (benchmarks/gpu.py --smoke); the optimizer and losses are
# the paper's. The demo, the overfit benchmark and the studies' smoke runs train the CPU recipe, cpu.yaml.
model:
  input_size: [96, 128]   # H, W: the image size the model sees (the loaders resize to it)
  backbone: resnet18
  # No pretrained weights offline: train the whole backbone with ordinary batch norm (frozen batch norm over random
  # statistics and a frozen random stem halved the overfit benchmark's AUC at equal epochs).
  backbone_from_scratch: true
  hidden_dim: 64
  nheads: 4
  enc_layers: 2
  dec_layers: 2
  dim_feedforward: 128
  dropout: 0.0
  num_queries: 20
  head_layers: 3
  keypoints: ibb32         # ibb32 | bb8 | fps8: the one keypoint setting (data, loss, predict follow it)
  variant: base
  rotest_hidden_dim: 128
  rotest_layers: 3
  rotest_dropout: 0.0
data:
  sources:
    - path: data/small
  augment:
    enabled: false
loader:
  batch_size: 8
  workers: 0
optim:
  lr: 1.0e-4
  backbone_lr: 1.0e-5
  weight_decay: 1.0e-4
  grad_clip: 0.1
schedule:
  epochs: 20
  lr_drop_epochs: [15]
  eval_every: 5
run:
  dir: runs/small
  device: cpu
  amp: false
  log_every: 5
  progress: true
