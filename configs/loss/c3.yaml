# Table IV loss weights C-3: CL=2, RL=0.5 (stack on top of egrasp.yaml)
model:
  lambda_cls: 2
  lambda_box: 0.5
