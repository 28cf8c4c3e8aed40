"""python -m ctdg_train {collect,subset,train,s-ctdg-image,cae,wre-ctdg,dynamics,d3qn,td3,td3bc,cql,export,validate,evaluate,
suite,study,strips,import-minari,export-minari} [flags]; flags come from each Args dataclass."""

import argparse
import signal
import sys

from . import (cae, collect, cql, d3qn, dynamics, evaluate, export, s_ctdg, s_ctdg_image, strips, study, subset, suite,
               td3, td3bc, validate, wre_ctdg)
from .cli import Failed, add_dataclass_arguments, parse_into
from .minari_io import EXPORT_COMMAND, IMPORT_COMMAND

COMMANDS = {
    "collect": (collect, "record transitions and ground-truth counterfactuals from a simulator"),
    "subset": (subset, "the first N observed transitions of a dataset; --oracle: with their recorded ground truth"),
    "train": (s_ctdg, "train S-CTDG (thesis §4.3.2, §5.3.2) on a collected dataset"),
    "s-ctdg-image": (s_ctdg_image, "train the image S-CTDG, a U-Net and a reward network (thesis §4.3.2, §5.3.2), "
                                   "on a dataset of `collect --render`"),
    "cae": (cae, "train the convolutional autoencoder of image states (thesis §4.3.1, §5.4.2) that WRe-CTDG "
                 "learns on"),
    "wre-ctdg": (wre_ctdg, "train WRe-CTDG (thesis §4.3.1, §5.3.1) on a dataset's observed transitions"),
    "dynamics": (dynamics, "train the dynamics baseline, a one-step forward model, on a dataset's observed transitions"),
    "d3qn": (d3qn, "train an offline D3QN policy (thesis §5.3.3, §5.4.4) on discrete-action datasets"),
    "td3": (td3, "train an offline TD3 policy (thesis §5.3.3, §5.4.4) on box-action datasets"),
    "td3bc": (td3bc, "train an offline TD3+BC policy (Fujimoto & Gu, 2021) on box-action datasets"),
    "cql": (cql, "train an offline D3QN with the CQL(H) regulariser (Kumar et al., 2020) on discrete-action datasets"),
    "export": (export, "export a trained run to ONNX per contract §2.1-§2.3"),
    "validate": (validate, "score an ONNX counterfactual model on a dataset's ground truth"),
    "evaluate": (evaluate, "run an ONNX policy in its real environment and print its return"),
    "import-minari": (IMPORT_COMMAND, "a Minari dataset (any storage backend) as a contract dataset of observations "
                                      "only: noise none, no ground truth"),
    "export-minari": (EXPORT_COMMAND, "a dataset, augmented or not, as a Minari dataset (counterfactuals as one-step "
                                      "episodes) or, --format d4rl, one flat D4RL-layout file"),
    "suite": (suite, "collect, train, export and score both frameworks on every environment, resumably"),
    "strips": (strips, "image strips of an augmented image dataset: observed, true and generated counterfactual frames"),
    "study": (study, "do counterfactuals make better offline policies? every data arm and learner, resumably"),
}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m ctdg_train", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help) in COMMANDS.items():
        add_dataclass_arguments(sub.add_parser(name, help=help, description=module.__doc__,
                                               formatter_class=argparse.RawDescriptionHelpFormatter),
                                module.Args)
    ns = parser.parse_args(argv)
    module = COMMANDS[ns.command][0]
    module.main(parse_into(module.Args, ns))


def run(argv=None) -> int:
    """`main` as a command: a refusal of its input (ValueError), a file that cannot be read or
    written (OSError) or a run that cannot finish (cli.Failed) is its message on standard error
    and exit status 1, not a traceback; SIGTERM ends the run as Ctrl-C does, through the
    writers' clean-up, so no temporary file stays."""
    signal.signal(signal.SIGTERM, _terminated)
    try:
        main(argv)
    except (ValueError, OSError, Failed) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


def _terminated(signum, frame):
    raise SystemExit(128 + signum)


if __name__ == "__main__":
    sys.exit(run())
