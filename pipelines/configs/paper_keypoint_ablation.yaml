# The paper's scale (GPU machines; documented, not run on the CPU): YOLOPose trained on YCB-V (real + synthetic
# training shards, 640 x 480) once per keypoint representation, tested on the imported YCB-V test shards
# (docs/bop.md: datagen import-bop BOP_ROOT train_real data/ycbv_train ; ... test data/ycbv_test). One part per GPU job:
#   yolopose-study-keypoint-ablation run paper --part $SLURM_ARRAY_TASK_ID   (0 fps8, 1 bb8, 2 ibb32)
# and, when all three have finished:  yolopose-study-keypoint-ablation aggregate paper
out: runs/keypoint_ablation_paper
base_config: paper
train_overrides:
  - pretrained=weights/detr-r50-e632da11.pth  # DETR's COCO checkpoint (yolopose/configs/paper.yaml), the paper's start
  - run.progress=false
representations: [fps8, bb8, ibb32]
train_data: data/ycbv_train
test_data: data/ycbv_test
score_threshold: 0.5
eval_batch_size: 16
