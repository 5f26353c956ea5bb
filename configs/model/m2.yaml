# Table II ablation model M2 (see evgrasp/models/variants.py; stack on top of egrasp.yaml)
model:
  model: m2
