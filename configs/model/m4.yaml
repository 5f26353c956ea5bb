# Table II ablation model M4 (see evgrasp/models/variants.py; stack on top of egrasp.yaml)
model:
  model: m4
