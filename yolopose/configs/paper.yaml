# YOLOPose V2 as in the paper (Hyperparameters section): ResNet50 DETR, N = 20 queries, IBB-32 keypoints, RotEst,
# AdamW lr 1e-4 (backbone 1e-5), weight decay 1e-4, 150 epochs then 50 at lr x 0.1, batch 32, gradient clip 0.1,
# 640 x 480 input, mixed precision on GPU. Meant for a GPU cluster (docs/training.md):
#   torchrun --nproc_per_node 8 -m yolopose.cli train paper data.sources.0.path=/data/ycbv_train
# Set `pretrained` to a local DETR COCO checkpoint (detr-r50-e632da11.pth), as the paper starts from COCO weights.
model:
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
pretrained: null
loss:
  keypoint_l1_weight: 1.0   # gamma
  cross_ratio_weight: 10.0  # delta
  pose_weight: 0.05         # the pose loss is weighted down by 0.05
data:
  sources:
    - path: data/ycbv_train   # real YCB-V train (datagen bop import) ...
      weight: 1.0
    - path: data/synthetic    # ... mixed with synthetic frames
      weight: 1.0
  input_size: [480, 640]
  min_visib_fract: 0.1
val:
  data:
    sources:
      - path: data/ycbv_test
        max_frames: 2000
  score_threshold: 0.5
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
  eval_every: 10
  checkpoint_every_steps: 1000
run:
  dir: runs/paper
  seed: 0
  device: auto
  amp: true
  amp_dtype: float16
  compile: false
  log_every: 50
