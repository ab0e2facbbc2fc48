# The paper's setting (a GPU machine; documented, not run on the CPU): the trained YOLOPose (20 queries, 640 x 480)
# on the imported YCB-V test shards (docs/bop.md), detections at score >= 0.5, a 4 x 4 patch grid.
out: runs/query_analysis_paper
checkpoint: runs/paper/last.pt   # the model after the schedule: nothing is selected on test frames
data_dir: data/ycbv_test
score_threshold: 0.5
grid: 4
attention_examples: 4
batch_size: 16
