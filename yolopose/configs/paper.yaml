# YOLOPose V2 as in the paper (Sections 3-4, "Hyperparameters"): ResNet50 DETR started from DETR's COCO weights,
# N = 20 queries, IBB-32 keypoints, RotEst, AdamW lr 1e-4 (backbone 1e-5), weight decay 1e-4, 150 epochs then 50 at
# lr x 0.1, batch 32, gradient clip 0.1, 640 x 480 input, trained on YCB-V's 80 real training videos and PoseCNN's
# synthetic images, no augmentation, no model selection. Meant for a GPU cluster (README, docs/training.md):
#   torchrun --nproc_per_node 8 -m yolopose.cli train paper pretrained=weights/detr-r50-e632da11.pth
# Without `pretrained` the run is refused: the backbone has DETR's frozen batch norm, stem and layer1.
model:
  input_size: [480, 640]   # H, W: the image size the model sees (the loaders resize to it)
  backbone: resnet50
  hidden_dim: 256
  nheads: 8
  enc_layers: 6
  dec_layers: 6
  dim_feedforward: 2048
  dropout: 0.1
  num_queries: 20
  keypoints: ibb32         # ibb32 | bb8 | fps8: the one keypoint setting (data, loss, predict follow it)
  variant: base
# DETR's COCO checkpoint, https://dl.fbaipublicfiles.com/detr/detr-r50-e632da11.pth (the paper's start).
pretrained: null
loss:
  keypoint_l1_weight: 1.0   # gamma
  cross_ratio_weight: 10.0  # delta
  pose_weight: 0.05         # the pose loss is weighted down by 0.05
  # Rotation and translation losses in millimetres, the unit of BOP's models and poses: in metres the pose terms
  # got 1e-4 of the clipped gradient and RotEst's steps were below AdamW's eps (docs/model.md, "Loss units").
  pose_units: mm
  # Squared cross ratios above 2x the ideal (not 4x) get no gradient: at initialisation the near-degenerate ratios
  # between 2x and 4x otherwise take so much of the clipped gradient that RotEst's stays below 10x AdamW's eps.
  cross_ratio_clamp: 2.0
data:
  # Weighted by their frames, so an epoch draws every frame once, as one dataset of both would.
  sources:
    - path: data/ycbv_real   # YCB-V train_real: 80 videos, 113,198 frames (datagen import-bop ... train_real)
      weight: 113198
    - path: data/ycbv_synt   # PoseCNN's synthetic set, 80,000 frames (datagen import-bop ... train_synt)
      weight: 80000
  min_visib_fract: 0.1
  augment:
    enabled: false   # the paper mentions none
# No validation: the model is last.pt after the 200 epochs, evaluated once on the test set. To watch a run, hold
# whole videos out of training and validate on them, e.g. data.sources.0.exclude_scene_ids=[0,20,40,70]
# 'val={data: {sources: [{path: data/ycbv_real, scene_ids: [0,20,40,70]}]}}'.
val: null
loader:
  batch_size: 32   # global: 4 per GPU on 8 GPUs
  workers: 8
optim:
  lr: 1.0e-4
  backbone_lr: 1.0e-5
  weight_decay: 1.0e-4
  grad_clip: 0.1
schedule:
  epochs: 200
  lr_drop_epochs: [150]
  lr_drop_factor: 0.1
  checkpoint_every_steps: 1000
run:
  dir: runs/paper
  seed: 0
  device: auto
  amp: true
  amp_dtype: auto   # bfloat16 where the GPU supports it (float16 with a GradScaler elsewhere); amp false: float32
  compile: false
  log_every: 50
