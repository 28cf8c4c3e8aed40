"""Counterfactual data generation for offline RL: the training half of the ctdg contract v1.

Subcommands (``python -m ctdg_train <subcommand> --help``):
  collect   record observed transitions with their ground-truth counterfactuals (MCAP)
  train     train S-CTDG on such a dataset
  export    export a trained run to ONNX (contract §2.1, §2.3)
  validate  score an ONNX counterfactual model on a dataset's ground truth
"""

FORMAT_VERSION = "1"
