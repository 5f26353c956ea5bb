# The demo's transfer step: small and fast on a 2-core CPU, like configs/demo.yaml (64 x 64, bf16,
# batch 16). Stack it on the transfer config; the source is the demo's source-stage checkpoint:
#   evgrasp fit --stage transfer --config configs/transfer.yaml --config configs/demo_transfer.yaml \
#       --transfer.source runs/demo/version_0/checkpoints/best.ckpt --data.frames NEURO.h5
#   evgrasp test --ckpt_path runs/demo/transfer/checkpoints/best.ckpt --data.frames NEURO.h5 \
#       --metrics_json runs/demo/transfer/metrics.json
# Only the heads train (no backward pass through the frozen shared layers), so an epoch costs
# less than a source-stage epoch (BENCHMARKS.md).
trainer:
  max_epochs: 15
  precision: auto
  default_root_dir: runs/demo/transfer
  log_every_n_steps: 5
  logger:
    - class_path: pytorch_lightning.loggers.CSVLogger
      init_args: {save_dir: runs/demo, name: transfer}
    - class_path: pytorch_lightning.loggers.TensorBoardLogger
      init_args: {save_dir: runs/demo, name: transfer}
model:
  input_size: [64, 64]      # must be the demo source's (configs/demo.yaml)
  channels_last: true
data:
  batch_size: 16
  num_workers: 0
  cache: true
  augment: false
checkpoint:
  dirpath: runs/demo/transfer/checkpoints
