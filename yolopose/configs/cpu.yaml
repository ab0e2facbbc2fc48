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
  # Two-stage queries (docs/model.md, docs/training.md "Third round"): with DETR's learned queries this model
  # collapsed to image-independent predictions on the CPU budget; the dense class head on the encoder tokens gives
  # the backbone a direct signal and selects the 9 tokens (all of a 72 x 96 input's 3 x 3 grid) that start the
  # decoder, so every query starts on the image's content. Scenes hold at most 4 objects.
  input_norm: true
  dense_class_head: true
  query_selection: true
  num_queries: 9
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
loss:
  # Recognition first: class and dense class terms x5 (the keypoint term dominated the shared layers' gradient and
  # the class loss stayed at the constant-prediction level).
  class_weight: 5.0
  dense_class_weight: 5.0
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
