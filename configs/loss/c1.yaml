# Table IV loss weights C-1: CL=1, RL=1 (stack on top of egrasp.yaml)
model:
  lambda_cls: 1
  lambda_box: 1
