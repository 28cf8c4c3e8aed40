"""Counterfactual data generation for offline RL: the training half of the ctdg contract v1.

Subcommands (``python -m ctdg_train <subcommand> --help``):
  collect   record observed transitions with their ground-truth counterfactuals (MCAP)
  train     train S-CTDG on such a dataset
  d3qn      train an offline D3QN policy (discrete actions) on datasets, augmented or not
  td3       train an offline TD3 policy (box actions) on datasets, augmented or not
  export    export a trained run to ONNX (contract §2.1-§2.3)
  validate  score an ONNX counterfactual model on a dataset's ground truth
  evaluate  run an ONNX policy (or a random one) in its real environment
"""

FORMAT_VERSION = "1"
