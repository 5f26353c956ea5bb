# Table IV loss weights C-2: CL=1, RL=0.5 (stack on top of egrasp.yaml)
model:
  lambda_cls: 1
  lambda_box: 0.5
