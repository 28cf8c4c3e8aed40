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

Image datasets keep the frames of `/ctdg/frames` that the kept records name, each before the
first transition that names it (§1.3). Everything outside the contract is copied through
untouched (§1): every other channel with its schema and all its messages, which go among the
kept transitions in time order and, past the last of them, at the end; every attachment; and
schemas no channel uses. Refused: files holding generated experience (`/ctdg/counterfactuals`,
`/ctdg/counterfactual_frames`), whose sources a subset may cut: subset first, then augment.

    python -m ctdg_train subset --data data.mcap --transitions 10000 --out subset.mcap
    python -m ctdg_train subset --data data.mcap --transitions 10000 --oracle --out oracle.mcap
    python -m ctdg_train subset --data data.mcap --transitions 10000 --ground-truth-share 0.1 --out gt10.mcap
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass

import numpy as np
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

from . import FORMAT_VERSION, ctdg_pb2
from .cli import arg
from .dataset import (COUNTERFACTUALS_TOPIC, METADATA_NAME, TRANSITIONS_TOPIC, DatasetWriter, check_metadata,
                      check_one_channel, check_output, decode_transition, mcap_records, new_frame, read_dataset,
                      unchanneled)
from .frames import COUNTERFACTUAL_FRAMES_TOPIC, FRAMES_TOPIC

ORACLE = "ground-truth"  # the `generator` and model id of the oracle's transitions
GENERATED_TOPICS = (COUNTERFACTUALS_TOPIC, COUNTERFACTUAL_FRAMES_TOPIC)  # §1.3, §1.4: refused
CONTRACT_TOPICS = (TRANSITIONS_TOPIC, FRAMES_TOPIC, *GENERATED_TOPICS)  # all other channels are copied


@dataclass
class Args:
    data: str = arg(help="MCAP dataset of observed transitions (python -m ctdg_train collect)")
    out: str = arg(help="MCAP file to write")
    transitions: int = arg(help="N: the first N observed transitions are kept (thesis §5.4.3: 10 000, Diabetes 20)",
                           minimum=1)
    oracle: bool = arg(False, "also write the kept transitions' recorded ground-truth counterfactuals on "
                              "/ctdg/counterfactuals (the oracle arm)")
    ground_truth_share: float = arg(1.0, "keep the recorded ground-truth counterfactuals of this share of the kept "
                                         "transitions, drawn at random, and drop the others' (not with --oracle)")
    seed: int = arg(0, "seeds the draw of --ground-truth-share")


@dataclass
class Source:
    """What a subset takes from its source file."""

    metadata: list[tuple[str, dict[str, str]]]  # every metadata record (name, map), in file order
    dataset: dict[str, str]  # the `ctdg.dataset` record
    observed: list[tuple[Message, ctdg_pb2.Transition]]  # /ctdg/transitions, in index order
    frames: dict[int, tuple[int, bytes]]  # /ctdg/frames: frame id -> (log_time, PNG)
    schemas: list[Schema]  # to copy: the other channels' and those of no channel, in file order
    channels: list[Channel]  # to copy: those outside the contract, in file order
    messages: list[Message]  # theirs, by log_time (file order among equal times)
    attachments: list[Attachment]
    profile: str  # the header's, which names the file's conventions to a reader (ctdg-infer keeps it too)


def read_records(path) -> Source:
    """The file's metadata records by name, its observed messages with their transitions, its
    frames and what it holds outside the contract, to be copied through untouched (§1): the
    other channels, their schemas and messages, schemas no channel uses, attachments.
    Refused: files holding generated experience (/ctdg/counterfactuals,
    /ctdg/counterfactual_frames), which a subset could not carry over faithfully: their sources
    may be cut."""
    metadata, observed, frames, messages, attachments, profile = [], [], {}, [], [], ""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        for record in mcap_records(path, f):
            if isinstance(record, Header):
                profile = record.profile
            elif isinstance(record, Metadata):
                metadata.append((record.name, dict(record.metadata)))
            elif isinstance(record, Schema):
                schemas.setdefault(record.id, record)  # the summary section (and chunks) may repeat them
            elif isinstance(record, Channel):
                if record.topic in CONTRACT_TOPICS:
                    check_one_channel(path, {i: c.topic for i, c in channels.items()}, record)
                channels.setdefault(record.id, record)
            elif isinstance(record, Attachment):
                attachments.append(record)
            elif isinstance(record, Message):
                if record.channel_id not in channels:
                    raise unchanneled(path, record)
                topic = channels[record.channel_id].topic
                if topic in GENERATED_TOPICS:
                    raise ValueError(f"{path} has messages on {topic!r}: generated experience, whose sources a "
                                     f"subset may cut (subset first, then augment)")
                if topic == TRANSITIONS_TOPIC:
                    observed.append((record, decode_transition(path, topic, record.data, len(observed) + 1)))
                elif topic == FRAMES_TOPIC:
                    frame_id, image = new_frame(path, FRAMES_TOPIC, record, frames)
                    frames[frame_id] = (record.log_time, image.data)
                else:
                    messages.append(record)
    dataset = next((m for name, m in metadata if name == METADATA_NAME), None)
    if dataset is None:
        raise ValueError(f"{path}: no `{METADATA_NAME}` metadata record")
    check_metadata(path, dataset)
    observed.sort(key=lambda m: m[1].index)
    if [t.index for _, t in observed] != list(range(len(observed))):
        raise ValueError(f"{path}: transition indices are not dense from 0")
    others = [c for c in channels.values() if c.topic not in CONTRACT_TOPICS]
    unknown = [c.topic for c in others if c.schema_id and c.schema_id not in schemas]
    if unknown:
        raise ValueError(f"{path}: channel {unknown[0]!r} names a schema the file does not hold")
    # the contract channels' schemas are the writer's own; any other schema is copied
    replaced = {c.schema_id for c in channels.values() if c.topic in CONTRACT_TOPICS} - {c.schema_id for c in others}
    messages.sort(key=lambda m: m.log_time)  # stable: file order among equal times
    return Source(metadata, dataset, observed, frames, [s for i, s in schemas.items() if i not in replaced], others,
                  messages, attachments, profile)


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
    check_output(args.out, args.data)
    source = read_records(args.data)
    # Everything the contract asks of the source (§1), as training would read it: channels'
    # encodings, every transition's shapes and values, frames before the transitions naming them.
    read_dataset(args.data, frames=True)
    observed = source.observed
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
    dataset = {k: v for k, v in source.dataset.items() if k != "format_version"}
    image = dataset["state_kind"] == "image"
    generated, copied, written_frames = 0, 0, set()
    with DatasetWriter(args.out, dataset, profile=source.profile) as writer:
        for name, record in source.metadata:
            if name != METADATA_NAME:
                writer.add_metadata(name, record)
        writer.add_metadata("ctdg.subset", {
            "tool": "ctdg_train.subset", "transitions": str(len(kept)), "of": str(len(observed)),
            "ground_truth_share": f"{args.ground_truth_share:g}",
            "transitions_with_ground_truth": str(int(with_truth.sum())), "seed": str(args.seed)})
        # what lies outside the contract goes through untouched (§1), under this file's ids
        for attachment in source.attachments:
            writer.copy_attachment(attachment)
        schema_ids = {0: 0} | {s.id: writer.copy_schema(s) for s in source.schemas}  # 0: no schema
        channel_ids = {c.id: writer.copy_channel(c, schema_ids[c.schema_id]) for c in source.channels}
        for (message, transition), truth in zip(kept, with_truth):
            if not truth:
                transition.ClearField("counterfactuals")
            # the other channels' messages in time order: those up to this transition go before it
            while copied < len(source.messages) and source.messages[copied].log_time <= message.log_time:
                other = source.messages[copied]
                writer.copy_message(channel_ids[other.channel_id], other)
                copied += 1
            if image:  # the frames it names, each before the first transition naming it (§1.3)
                for frame in [*transition.state_frames, transition.next_frame_id,
                              *(o.next_frame_id for o in transition.counterfactuals)]:
                    if frame in written_frames:
                        continue
                    log_time, png = source.frames[frame]  # read_dataset found it written before
                    writer.write_frame(frame, png, log_time)
                    written_frames.add(frame)
            writer.write(transition, log_time=message.log_time)
            if args.oracle:
                for outcome in transition.counterfactuals:
                    writer.write_counterfactual(oracle_transition(generated, transition, outcome), message.log_time)
                    generated += 1
        for other in source.messages[copied:]:  # those past the last kept transition
            writer.copy_message(channel_ids[other.channel_id], other)
        if args.oracle:
            # the fields of ctdg-infer augment's record (contract §1.4); nothing here is random
            writer.add_metadata("ctdg.augmentation", {
                "format_version": FORMAT_VERSION, "model_id": ORACLE, "framework": "oracle",
                "factor": f"{(len(kept) + generated) / len(kept):g}", "seed": "none", "backend": "none",
                "observed": str(len(kept)), "counterfactuals": str(generated),
                "tool": f"ctdg_train.subset {importlib.metadata.version('ctdg_train')}"})
    print(f"wrote {args.out}: the first {len(kept)} of {len(observed)} observed transitions"
          + (f" and their {generated} recorded ground-truth counterfactuals" if args.oracle else "")
          + (f", {len(written_frames)} frames" if image else "")
          + (f", {len(source.messages)} messages on {len(source.channels)} other channels" if source.channels else ""))
