# The paper's setting (seed 004, Table I): CSA-AIncepNet, 224 x 224 x 3, Adam 1e-3, batch 16,
# 100 epochs, loss = 2.0 x cross-entropy + 0.5 x MSE, checkpoint the best val/loss.
# evgrasp fit --config configs/egrasp.yaml --data.frames FRAMES.h5
seed_everything: 0
trainer:
  max_epochs: 100
  accelerator: auto
  devices: 1
  precision: auto          # bf16-mixed where the hardware computes bf16, else 32-true (or 16-mixed on older GPUs)
  default_root_dir: runs/egrasp
  logger:
    - class_path: pytorch_lightning.loggers.CSVLogger
      init_args: {save_dir: runs, name: egrasp}
    - class_path: pytorch_lightning.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: egrasp}
model:
  model: csa_aincepnet
  input_size: [224, 224]
  lambda_cls: 2.0
  lambda_box: 0.5
  lr: 0.001
data:
  split: image
  val_fraction: 0.15
  test_fraction: 0.15
  seed: 0
  batch_size: 16
  num_workers: 2
  augment: false
checkpoint:
  monitor: val/loss
  mode: min
  save_last: true
  filename: best
