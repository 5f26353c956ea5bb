# Table II ablation model M5 (see evgrasp/models/variants.py; stack on top of egrasp.yaml)
model:
  model: m5
