# CPU smoke run: the object-query analysis of the keypoint-ablation smoke's IBB-32 model on its held-out sequences
# (trained here first unless that study has finished it; measured wall times: docs/studies.md).
out: runs/query_analysis_smoke
keypoint_ablation:
  config: smoke
  out: runs/keypoint_ablation_smoke
  representation: ibb32
score_threshold: 0.3
attention_examples: 4
device: cpu
torch_threads: 1
