"""The study's observed subsets and its oracle arm (thesis §5.4.3: "only a subset of the original
dataset was used for generating counterfactual data").

`subset` writes the first N observed transitions of a dataset, each record whole (its noise
and its ground-truth counterfactuals included, so generators can still be trained and scored on
the subset alone), into a new dataset by the contract, with the source's metadata records.
`--oracle` also writes, on `/ctdg/counterfactuals`, the simulator's recorded ground-truth
outcomes of those transitions as generated transitions (contract §1.4): the arm that shows the
most any generator could add. It reads only what the collector recorded; it runs no simulator
and no model. `--ground-truth-share P` keeps the recorded counterfactuals of only a share P of
the kept transitions, drawn at random (the ablation of S-CTDG's prerequisite: ground truth for
few transitions, augmentation of all).

    python -m ctdg_train subset --data data.mcap --transitions 10000 --out subset.mcap
    python -m ctdg_train subset --data data.mcap --transitions 10000 --oracle --out oracle.mcap
    python -m ctdg_train subset --data data.mcap --transitions 10000 --ground-truth-share 0.1 --out gt10.mcap
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass

import numpy as np
from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from . import FORMAT_VERSION, ctdg_pb2
from .cli import arg
from .dataset import METADATA_NAME, TRANSITIONS_TOPIC, DatasetWriter

ORACLE = "ground-truth"  # the `generator` and model id of the oracle's transitions


@dataclass
class Args:
    data: str = arg(help="MCAP dataset of observed transitions (python -m ctdg_train collect)")
    out: str = arg(help="MCAP file to write")
    transitions: int = arg(help="N: the first N observed transitions are kept (thesis §5.4.3: 10 000, Diabetes 20)")
    oracle: bool = arg(False, "also write the kept transitions' recorded ground-truth counterfactuals on "
                              "/ctdg/counterfactuals (the oracle arm)")
    ground_truth_share: float = arg(1.0, "keep the recorded ground-truth counterfactuals of this share of the kept "
                                         "transitions, drawn at random, and drop the others' (not with --oracle)")
    seed: int = arg(0, "seeds the draw of --ground-truth-share")


def read_records(path) -> tuple[dict[str, dict[str, str]], list[tuple[Message, ctdg_pb2.Transition]]]:
    """The file's metadata records by name and its observed messages with their transitions.
    Refused: files holding anything a subset could not carry over faithfully (generated
    transitions, whose sources may be cut, other channels, attachments)."""
    metadata, observed, topics = {}, [], {}
    with open(path, "rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, Metadata):
                metadata.setdefault(record.name, dict(record.metadata))
            elif isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Attachment):
                raise ValueError(f"{path} has attachment {record.name!r}; subset copies observed datasets only")
            elif isinstance(record, Message):
                if topics.get(record.channel_id) != TRANSITIONS_TOPIC:
                    raise ValueError(f"{path} has messages on {topics.get(record.channel_id)!r}; subset copies "
                                     f"datasets holding {TRANSITIONS_TOPIC} alone (subset first, then augment)")
                observed.append((record, ctdg_pb2.Transition.FromString(record.data)))
    if METADATA_NAME not in metadata:
        raise ValueError(f"{path}: no `{METADATA_NAME}` metadata record")
    if metadata[METADATA_NAME].get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: dataset format_version {metadata[METADATA_NAME].get('format_version')!r}, "
                         f"this tool writes version {FORMAT_VERSION}")
    observed.sort(key=lambda m: m[1].index)
    if [t.index for _, t in observed] != list(range(len(observed))):
        raise ValueError(f"{path}: transition indices are not dense from 0")
    return metadata, observed


def oracle_transition(index: int, source: ctdg_pb2.Transition, outcome: ctdg_pb2.Outcome) -> ctdg_pb2.Transition:
    """A recorded outcome as a generated transition (contract §1.4): the source's episode, step and
    state, the outcome's action, frame, reward and termination, the source's truncation."""
    return ctdg_pb2.Transition(
        index=index, episode=source.episode, step=source.step, state=source.state,
        state_frames=source.state_frames, action=outcome.action, discrete_action=outcome.discrete_action,
        next_frame=outcome.next_frame, next_frame_id=outcome.next_frame_id, reward=outcome.reward,
        terminated=outcome.terminated, truncated=source.truncated, origin=ctdg_pb2.COUNTERFACTUAL,
        source_index=source.index, generator=ORACLE)


def main(args: Args) -> None:
    metadata, observed = read_records(args.data)
    if not 1 <= args.transitions <= len(observed):
        raise ValueError(f"--transitions {args.transitions}: {args.data} has {len(observed)} observed transitions")
    kept = observed[:args.transitions]
    if args.oracle and not any(t.counterfactuals for _, t in kept):
        raise ValueError(f"{args.data} records no ground-truth counterfactuals: there is no oracle to write")
    if not 0.0 <= args.ground_truth_share <= 1.0 or (args.oracle and args.ground_truth_share < 1.0):
        raise ValueError(f"--ground-truth-share {args.ground_truth_share}: a share in [0, 1], and 1 with --oracle")
    # which transitions keep their ground truth: a random share, the same for a given seed
    with_truth = np.zeros(len(kept), bool)
    drawn = np.random.default_rng(args.seed).permutation(len(kept))
    with_truth[drawn[:round(args.ground_truth_share * len(kept))]] = True
    dataset = {k: v for k, v in metadata[METADATA_NAME].items() if k != "format_version"}
    generated = 0
    with DatasetWriter(args.out, dataset) as writer:
        for name, record in metadata.items():
            if name != METADATA_NAME:
                writer.add_metadata(name, record)
        writer.add_metadata("ctdg.subset", {
            "tool": "ctdg_train.subset", "transitions": str(len(kept)), "of": str(len(observed)),
            "ground_truth_share": f"{args.ground_truth_share:g}",
            "transitions_with_ground_truth": str(int(with_truth.sum())), "seed": str(args.seed)})
        for (message, transition), truth in zip(kept, with_truth):
            if not truth:
                transition.ClearField("counterfactuals")
            writer.write(transition, log_time=message.log_time)
            if args.oracle:
                for outcome in transition.counterfactuals:
                    writer.write_counterfactual(oracle_transition(generated, transition, outcome), message.log_time)
                    generated += 1
        if args.oracle:
            # the fields of ctdg-infer augment's record (contract §1.4); nothing here is random
            writer.add_metadata("ctdg.augmentation", {
                "format_version": FORMAT_VERSION, "model_id": ORACLE, "framework": "oracle",
                "factor": f"{(len(kept) + generated) / len(kept):g}", "seed": "none", "backend": "none",
                "observed": str(len(kept)), "counterfactuals": str(generated),
                "tool": f"ctdg_train.subset {importlib.metadata.version('ctdg_train')}"})
    print(f"wrote {args.out}: the first {len(kept)} of {len(observed)} observed transitions"
          + (f" and their {generated} recorded ground-truth counterfactuals" if args.oracle else ""))
