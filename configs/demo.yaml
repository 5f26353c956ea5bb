# A small, fast setting for a 2-core CPU without GPU (the demo): CSA-AIncepNet at 96 x 96,
# a few epochs, larger batches. Stack it on the paper's config:
#   evgrasp fit --config configs/egrasp.yaml --config configs/demo.yaml --data.frames FRAMES.h5
# Throughput figures behind these choices: docs/bench_train.md.
trainer:
  max_epochs: 12
  precision: 32-true        # bf16-mixed: see docs/bench_train.md before switching
  default_root_dir: runs/demo
  log_every_n_steps: 5
  logger:
    - class_path: pytorch_lightning.loggers.CSVLogger
      init_args: {save_dir: runs, name: demo}
    - class_path: pytorch_lightning.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: demo}
model:
  input_size: [96, 96]
  channels_last: false
data:
  batch_size: 32
  num_workers: 1
  augment: false
