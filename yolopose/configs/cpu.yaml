# The CPU recipe (docs/training.md, "A CPU recipe that generalizes"): what it changes from the paper and why.
model:
  input_size: [120, 160]   # H, W: the image size the model sees (the loaders resize to it)
  # ImageNet EfficientNet-Lite0, its weights shipped inside a pinned PyPI package (no download): DETR's pretrained
  # start (frozen batch norm, stem and first stage frozen) at 4.7 M parameters, 19.6 img/s training at 120 x 160.
  backbone: efficientnet_lite0
  # Stride 16 (dilated last stages): 8 x 10 tokens at 120 x 160 instead of 4 x 5.
  backbone_stride: 16
  hidden_dim: 64
  nheads: 4
  enc_layers: 2
  dec_layers: 2
  dim_feedforward: 128
  dropout: 0.0
  # Two-stage queries (docs/model.md; docs/experiments/2026-12-24-cpu-recipe-from-scratch.md): the dense class head
  # on the encoder tokens selects the 9 tokens that start the decoder, so every query starts on the image's content
  # (with learned queries every image got the same boxes at this budget). Scenes hold at most
  # 4 objects. Local peaks of the dense scores are selected first (one proposal per object, not its neighbours).
  input_norm: true
  dense_class_head: true
  query_selection: true
  query_peaks: true
  num_queries: 9
  head_layers: 3
  # Localisation from the selected token (Deformable DETR's reference points) and keypoints as box offsets, RotEst
  # reading offsets + box: after 1000 steps held-out AUC ADD-S / ADD(-S) 43.8 / 18.5, translation 7.0 cm, against
  # 36.1 / 11.3, 10.2 cm for absolute image coordinates (docs/experiments/2026-12-24-rotation.md).
  reference_points: true
  keypoint_frame: box
  variant: base
  rotest_hidden_dim: 128
  rotest_layers: 3
  rotest_dropout: 0.0
data:
  sources:
    - path: data/train
  augment:
    enabled: false
val:
  data:
    sources:
      - path: data/test
  score_threshold: 0.5
loader:
  batch_size: 8
  workers: 0
loss:
  # Recognition first: class and dense class terms x5 (the keypoint term dominated the shared layers' gradient and
  # the class loss stayed at the constant-prediction level).
  class_weight: 5.0
  dense_class_weight: 5.0
  # No cross-ratio term: its gradient grows as 1 / (object size) and was 250 of the global gradient norm of 251 on
  # the overfit benchmark, so clipping at 0.1 left every other term 1/2500 of its gradient; without it keypoints
  # reached 10.9 px after 100 steps instead of 36 px, and RotEst its goal (docs/experiments/2026-12-24-rotation.md).
  cross_ratio_weight: 0.0
optim:
  lr: 1.0e-3
  # Pretrained features move 10x slower than the freshly initialised transformer and heads (DETR's ratio).
  backbone_lr: 1.0e-4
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
  # A bar on a terminal, a line per epoch (and per held-out evaluation) in a log file.
  progress: true
