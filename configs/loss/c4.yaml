# Table IV loss weights C-4: CL=0.5, RL=1 (stack on top of egrasp.yaml)
model:
  lambda_cls: 0.5
  lambda_box: 1
