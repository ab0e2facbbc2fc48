# CPU smoke run (measured wall times: docs/studies.md): the paper's nesting (each subset = the previous + the same
# number of new sequences, all + the same synthetic set) at a quarter of its scale in sequences and far fewer frames.
# Each part prints its training's progress (a line per epoch).
out: runs/datasize_smoke
base_config: cpu  # the CPU recipe (yolopose/configs/cpu.yaml); its validation is switched off per subset
train_overrides:
  - data.epoch_length=64  # equal compute per subset: 8 steps per epoch whatever the subset size
  - schedule.epochs=40
  - schedule.lr_drop_epochs=[32]
  - schedule.eval_every=0
subsets: [4, 8, 12, 16, 20]
generated:  # pipelines.recipe.RecipeData (the recipe's 160 x 120 scenes, closer objects) + the study's counts
  objects: builtin
  obj_ids: [1, 2, 3, 4, 5]
  frames_per_sequence: 10
  # Many short held-out sequences: the 95 % intervals resample whole sequences (pipelines.recipe.HELD_OUT_*).
  test_sequences: 32
  test_frames_per_sequence: 4
  synthetic_images: 40
  seed: 0
score_threshold: 0.5
torch_threads: 1
