"""Counterfactual data generation for offline RL: the training half of the ctdg contract v1.

Subcommands (``python -m ctdg_train <subcommand> --help``):
  collect   record observed transitions with their ground-truth counterfactuals (MCAP)
  subset    the first N observed transitions of a dataset; --oracle adds their recorded ground truth
  train     train S-CTDG on such a dataset
  s-ctdg-image  train the image S-CTDG (a U-Net) on a dataset of `collect --render`
  cae       train the convolutional autoencoder of image states that WRe-CTDG learns on
  wre-ctdg  train WRe-CTDG on a dataset's observed transitions
  dynamics  train a one-step forward model (the no-abduction baseline) on observed transitions
  d3qn      train an offline D3QN policy (discrete actions) on datasets, augmented or not
  td3       train an offline TD3 policy (box actions) on datasets, augmented or not
  td3bc     train an offline TD3+BC policy (box actions): TD3 with behaviour cloning
  cql       train an offline D3QN with the CQL(H) regulariser (discrete actions)
  export    export a trained run to ONNX (contract §2.1-§2.3)
  validate  score an ONNX counterfactual model on a dataset's ground truth
  evaluate  run an ONNX policy (or a random one) in its real environment
  import-minari  a Minari dataset as a contract dataset of observations only
  export-minari  a dataset, augmented or not, as a Minari dataset or a D4RL-layout file
  strips    image strips of an augmented image dataset: observed, true and generated frames
  suite     the generators on every environment, trained, exported and scored, resumably
  study     do counterfactuals make better offline policies? every data arm and learner, resumably
"""

FORMAT_VERSION = "1"
MIN_OPSET = 17  # §2: the earliest default-domain opset of a contract model (ctdg-infer's `onnx::MIN_OPSET`)
