# Table II ablation model M3 (see evgrasp/models/variants.py; stack on top of egrasp.yaml)
model:
  model: m3
