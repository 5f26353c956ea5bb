# Table IV loss weights C-6: CL=0.5, RL=0.5 (stack on top of egrasp.yaml)
model:
  lambda_cls: 0.5
  lambda_box: 0.5
