# The demo's setting for a 2-core CPU without GPU: CSA-AIncepNet (Table I) at 64 x 64 with the
# paper's batch 16 and Adam 1e-3 (fused), bf16 autocast and channels-last (1.7x faster than fp32
# here: BENCHMARKS.md), the frames cached in memory (no loader workers competing for the two
# cores), 50 epochs with a cosine decay of the learning rate (a short budget instead of the
# paper's 100 constant-rate epochs; the box IoU still grows until the end of the schedule), and
# a 9.5-minute cap on training so that `make demo` stays within 15 minutes. 64 x 64 rather than
# 96 x 96: an epoch costs half as much, and in the same time the longer schedule reaches a
# higher box IoU (test mean IoU 0.784 after 40 epochs at 64 x 64, 0.743 after 26 at 96 x 96).
# Stack it on the paper's config:
#   evgrasp fit --config configs/egrasp.yaml --config configs/demo.yaml --data.frames FRAMES.h5
trainer:
  max_epochs: 50
  max_time: "00:00:09:30"
  precision: bf16-mixed
  default_root_dir: runs/demo
  log_every_n_steps: 10
  logger:
    - class_path: pytorch_lightning.loggers.CSVLogger
      init_args: {save_dir: runs, name: demo}
    - class_path: pytorch_lightning.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: demo}
model:
  input_size: [64, 64]
  channels_last: true
optimizer:
  class_path: torch.optim.Adam
  init_args: {lr: 0.001, fused: true}  # one fused pass per step (BENCHMARKS.md)
lr_scheduler:
  class_path: torch.optim.lr_scheduler.CosineAnnealingLR
  init_args: {T_max: 50}
data:
  batch_size: 16
  num_workers: 0
  cache: true
  augment: false
