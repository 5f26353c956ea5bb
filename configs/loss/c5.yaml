# Table IV loss weights C-5: CL=0.5, RL=2 (stack on top of egrasp.yaml)
model:
  lambda_cls: 0.5
  lambda_box: 2
