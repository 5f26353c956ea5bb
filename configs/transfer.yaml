# Transfer stage (seed 004, section II-F, Fig. 4): the shared layers of a model trained on the
# E-Grasp domain, frozen; the heads fine-tuned on Neuro-Grasp (box head initialised from the
# source, a new classification layer for the target's classes). Same optimiser, batch and loss
# as the source stage (Table I); the paper does not give the number of fine-tuning epochs.
# evgrasp fit --stage transfer --config configs/transfer.yaml \
#     --transfer.source runs/egrasp/version_0/checkpoints/best.ckpt --data.frames NEURO.h5
seed_everything: 0
trainer:
  max_epochs: 100
  accelerator: auto
  devices: 1
  precision: auto          # bf16-mixed where the hardware computes bf16, else 32-true (or 16-mixed on older GPUs)
  default_root_dir: runs/neuro_transfer
  logger:
    - class_path: pytorch_lightning.loggers.CSVLogger
      init_args: {save_dir: runs, name: neuro_transfer}
    - class_path: pytorch_lightning.loggers.TensorBoardLogger
      init_args: {save_dir: runs, name: neuro_transfer}
model:
  model: csa_aincepnet        # must be the source's model (its backbone is loaded, frozen)
  input_size: [224, 224]      # the source's input size, or the heads cannot be kept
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
transfer:
  source: null                # the source checkpoint (required unless --ckpt_path resumes)
  unfreeze_at_epoch: null     # e.g. 20: from that epoch the shared layers train too ...
  backbone_lr_factor: 0.1     # ... at 0.1 x the heads' learning rate
  keep_classifier: false      # true keeps the source's class layer (same class count only)
iou_curve:
  step: 0.05                  # iou_curve_<split>.json/.png in the log directory
