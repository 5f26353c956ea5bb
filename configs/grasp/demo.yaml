# The oriented-grasp demo's setting for a 2-core CPU (tools/demo_grasp.py), stacked on
# grconvnet.yaml + events/grconvnet.yaml: GR-ConvNet at width 16 (477 K parameters) on 64 x 64
# event frames, the angle and width losses of the grasp pixels weighted up (0.03 -> 0.81
# validation accuracy in 5-6 epochs: docs/training.md), the training frames augmented (any
# rotation, flips, zoom, shifts: without it validation stalls at ~0.80 on recordings never seen,
# with it 0.95-0.99), channels-last, Adam 1e-3 with a cosine decay, fitted by the TimeBudget
# callback into 7 minutes; the best validation rectangle-metric accuracy is kept.
stage: pixel
trainer:
  max_epochs: 40
  max_time: "00:00:08:00"
  logger:
    - class_path: pytorch_lightning.loggers.CSVLogger
      init_args: {save_dir: runs, name: demo-grasp}
  callbacks:
    - class_path: evgrasp.training.callbacks.TimeBudget
      init_args: {minutes: 7.0}
model:
  input_size: 64
  model_options: {channel_size: 16}
  grasp_pixel_weight: 20.0
  channels_last: true    # NHWC: 1.2x the training steps of NCHW at this size (BENCHMARKS.md)
optimizer:
  class_path: torch.optim.Adam
  init_args: {lr: 0.001, fused: true}
lr_scheduler:
  class_path: torch.optim.lr_scheduler.CosineAnnealingLR
  init_args: {T_max: 40}
data:
  batch_size: 16
  cache: true
  augment: true
