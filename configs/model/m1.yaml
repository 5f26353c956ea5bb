# Table II ablation model M1 (see evgrasp/models/variants.py; stack on top of egrasp.yaml)
model:
  model: m1
