# The paper's scale (GPU machines; documented, not run on the CPU): YOLOPose A on 16 .. 80 of YCB-V's 80 training
# videos, each + the complete synthetic set, tested on the 12 test videos. Import the shards first (docs/bop.md):
#   datagen import-bop BOP_ROOT train_real data/ycbv_train_real  (then test data/ycbv_test, train_synt data/ycbv_train_synt)
# then run one part per GPU job:  yolopose-study-datasize run paper --part $SLURM_ARRAY_TASK_ID
# and, when all five have finished:  yolopose-study-datasize aggregate paper
out: runs/datasize_paper
base_config: paper
train_overrides:
  - pretrained=weights/detr-r50-e632da11.pth  # DETR's COCO checkpoint (yolopose/configs/paper.yaml), the paper's start
  - model.variant=A
  - run.progress=false
subsets: [16, 32, 48, 64, 80]
real_train: data/ycbv_train_real
real_test: data/ycbv_test
synthetic: data/ycbv_train_synt
score_threshold: 0.5
