# The CPU recipe that generalizes to held-out generated sequences (benchmarks/generalize.py, docs/training.md).
model:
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
  variant: base
  rotest_hidden_dim: 128
  rotest_layers: 3
  rotest_dropout: 0.0
data:
  sources:
    - path: data/train
  input_size: [72, 96]
  augment:
    enabled: false
val:
  data:
    sources:
      - path: data/test
    input_size: [72, 96]
  score_threshold: 0.5
loader:
  batch_size: 8
  workers: 0
optim:
  lr: 1.0e-3
  backbone_lr: 1.0e-3
  weight_decay: 1.0e-4
  grad_clip: 0.1
schedule:
  epochs: 10
  lr_drop_epochs: [8]
  eval_every: 2
run:
  dir: runs/cpu
  device: cpu
  amp: false
  log_every: 20
  progress: false
