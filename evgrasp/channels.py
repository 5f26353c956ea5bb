"""The encodings' channel names, in the model's default channel order: defined once, here.

The encoder (:mod:`evgrasp.encode.config`), inference (:mod:`evgrasp.inference.spec`) and the
toy frames files (:mod:`evgrasp.data.toy`) all take them from this module, which imports
nothing, so that reading the constant costs none of NumPy, Numba, h5py or PyTorch.
"""

#: every encoding the kernels know, in the model's default channel order
CHANNELS: tuple[str, ...] = ("frequency", "sae", "lif")
