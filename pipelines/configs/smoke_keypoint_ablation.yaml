# CPU smoke run (measured wall times: docs/studies.md): three trainings of the CPU recipe (FPS-8, BB-8, IBB-32
# keypoints) on the same generated sequences, each evaluated with EPnP, EPnP R + head t and the heads on held-out
# sequences. Each training prints its progress (a line per epoch).
out: runs/keypoint_ablation_smoke
base_config: cpu
train_overrides:
  - schedule.epochs=10
  - schedule.lr_drop_epochs=[8]
  - schedule.eval_every=0
representations: [fps8, bb8, ibb32]
generated:  # pipelines.recipe.RecipeData (160 x 120, 2-4 objects at 0.45-0.9 m) + the study's counts
  objects: builtin
  obj_ids: [1, 2, 3, 4, 5]
  frames_per_sequence: 10
  train_sequences: 24
  # Many short held-out sequences: the 95 % intervals resample whole sequences (pipelines.recipe.HELD_OUT_*).
  test_sequences: 32
  test_frames_per_sequence: 4
score_threshold: 0.5
eval_device: cpu
torch_threads: 1
