# The demo's setting for a 2-core machine without GPU: CSA-AIncepNet (Table I) at 64 x 64 with
# the paper's batch 16 and Adam 1e-3 (fused), precision auto (bf16-mixed on CPUs with bf16
# units, 1.7x faster than fp32 on the AMX Xeon; fp32 elsewhere, where bf16 is emulated and 8x
# slower: BENCHMARKS.md), channels-last (faster in both), the frames cached in memory (no loader
# workers competing for the two cores), up to 50 epochs with a cosine decay of the learning rate
# (a short budget instead of the paper's 100 constant-rate epochs; the box IoU still grows until
# the end of the schedule). The TimeBudget callback fits the epochs, and the cosine schedule
# with them, into 9 minutes on a slower machine; max_time is the hard stop behind it, so that
# `make demo` stays within 15 minutes. 64 x 64 rather than 96 x 96: an epoch costs half as much,
# and in the same time the longer schedule reaches a higher box IoU. Loss weights C-5 instead of
# the paper's default C-3: 27 epochs at 64 x 64 on an AVX2 EPYC gave mean IoU 0.804 (accuracy
# 0.996) with C-5 against 0.747 (0.992) with C-3, image-wise (BENCHMARKS.md).
#
# Split: recording-wise (whole recordings of every class kept out for validation and test, the
# figure a user meets on a new recording); 10 % of the frames of every training recording are
# held out too, for the paper's image-wise figure (`--data.test_on holdout`).
# Stack it on the paper's config:
#   evgrasp fit --config configs/egrasp.yaml --config configs/demo.yaml --data.frames FRAMES.h5
trainer:
  max_epochs: 50
  max_time: "00:00:09:30"
  precision: auto
  default_root_dir: runs/demo
  log_every_n_steps: 10
  logger:
    - class_path: pytorch_lightning.loggers.CSVLogger
      init_args: {save_dir: runs, name: demo}
    - class_path: pytorch_lightning.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: demo}
  callbacks:
    - class_path: evgrasp.training.callbacks.TimeBudget
      init_args: {minutes: 9.0}
model:
  input_size: [64, 64]
  channels_last: true
  lambda_cls: 0.5   # the paper's loss weights C-5 (Table IV): in a short schedule the box
  lambda_box: 2.0   # converges later than the class (test mean IoU 0.80 vs 0.75 with C-3)
optimizer:
  class_path: torch.optim.Adam
  init_args: {lr: 0.001, fused: true}  # one fused pass per step (BENCHMARKS.md)
lr_scheduler:
  class_path: torch.optim.lr_scheduler.CosineAnnealingLR
  init_args: {T_max: 50}
data:
  split: recording
  holdout_fraction: 0.1
  batch_size: 16
  num_workers: 0
  cache: true
  augment: false
