"""Both halves accept and refuse the same datasets (CONTRACT.md §1).

A seeded campaign writes small Acrobot datasets with the plain mcap writer, each with up to two
edits drawn from what the contract rules on: the `ctdg.dataset` record, a transition's fields
(observed or generated), its recorded outcomes, the frames and where they are written.
python_train's reader and ctdg-infer then read each one: `eval` with the shipped CQL policy for
numeric states, `augment` with the image S-CTDG for image states (both hold each observed
transition, its recorded outcomes and its frames to the record, and `eval` an augmented
dataset's counterfactuals). Both must accept it, or both refuse it.

The binary comes from $CTDG_INFER (scripts/test.sh sets it) or the default cargo target.
"""

import io
import math
import pathlib
import random
import subprocess

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from conftest import ctdg_infer
from ctdg_train import ctdg_pb2, frames
from ctdg_train.dataset import COUNTERFACTUALS_TOPIC, TRANSITIONS_TOPIC, read_dataset, schema_data
from ctdg_train.frames import FRAMES_TOPIC

REPO = pathlib.Path(__file__).resolve().parents[2]
POLICY = REPO / "models/acrobot/cql.onnx"
IMAGE_MODEL = REPO / "models/acrobot/s-ctdg-image.onnx"
RECORD = {"format_version": "1", "env": "Acrobot-v1", "stack_len": "2", "action_space": "discrete:3", "dt": "0.2"}
NUMERIC = {**RECORD, "state_kind": "numeric", "state_dim": "6", "noise": "process:normal:0:0.01"}
IMAGE = {**RECORD, "state_kind": "image", "image_shape": "3,64,64", "noise": "none"}
VALUES = ["", "0", "-1", "2", "6", "nan", "inf", "0.2", " 0.2", "+6", "06", "6.0", "\t6", "discrete:3", "discrete:4",
          "box:3:-1:1", "none", "observation:normal:0:1", "process:uniform:0:1", "numeric", "image", "3,8,8", "x",
          # Out of range as ctdg-infer reads them: a 32-bit float's bound and noise, 32 bits of actions.
          "box:3:-1e39:1", "box:3:0:1e-50", "process:normal:0:1e39", "discrete:4294967296"]
NON_FINITE = [math.nan, math.inf, -math.inf]


def numeric_transitions(n):
    """`n` Acrobot transitions, each with the outcomes of the two other actions and its noise."""
    return [ctdg_pb2.Transition(
        index=i, episode=i // 5, step=i % 5, state=[0.1 * i] * 12, next_frame=[0.2] * 6, discrete_action=i % 3,
        reward=-1.0, noise=[0.01] * 6,
        counterfactuals=[ctdg_pb2.Outcome(discrete_action=b, next_frame=[0.3] * 6, reward=-1.0)
                         for b in range(3) if b != i % 3]) for i in range(n)]


def counterfactuals(ts):
    """Generated experience made from `ts` (§1.4), one for each: its next action, a new frame;
    it keeps its source's noise and recorded outcomes, which no reader takes from it."""
    return [ctdg_pb2.Transition(
        index=t.index, episode=t.episode, step=t.step, state=t.state, next_frame=[0.4] * 6,
        discrete_action=(t.discrete_action + 1) % 3, reward=-1.0, noise=t.noise, counterfactuals=t.counterfactuals,
        origin=ctdg_pb2.COUNTERFACTUAL, source_index=t.index, generator="s-ctdg") for t in ts]


def transition_edits(t, rng):
    """The edits of a numeric transition, its outcomes included."""
    o = t.counterfactuals[0]
    return [
        lambda: setattr(t, "index", rng.choice([t.index + 1, 0, 10 ** 6])),
        lambda: t.state.pop(),
        lambda: t.state.append(0.0),
        lambda: t.next_frame.append(0.0),
        lambda: t.state.__setitem__(rng.randrange(12), rng.choice(NON_FINITE)),
        lambda: t.next_frame.__setitem__(0, rng.choice(NON_FINITE)),
        lambda: setattr(t, "reward", rng.choice(NON_FINITE)),
        lambda: t.noise.append(0.0),
        lambda: t.noise.__setitem__(0, rng.choice(NON_FINITE)),
        lambda: t.ClearField("noise"),
        lambda: setattr(t, "discrete_action", rng.choice([3, 2 ** 31])),
        lambda: t.action.extend([0.5, math.nan][:rng.randrange(1, 3)]),  # a box action, ignored for discrete
        lambda: t.state_frames.extend([1, 2]),
        lambda: setattr(t, "next_frame_id", 5),
        lambda: setattr(t, "origin", rng.choice([ctdg_pb2.COUNTERFACTUAL, 5])),
        lambda: (setattr(t, "source_index", 3), setattr(t, "generator", "x")),
        lambda: o.next_frame.append(0.0),
        lambda: o.next_frame.__setitem__(0, rng.choice(NON_FINITE)),
        lambda: setattr(o, "reward", rng.choice(NON_FINITE)),
        lambda: setattr(o, "discrete_action", 3),
        lambda: o.action.append(math.nan),
        lambda: setattr(o, "next_frame_id", 9),
    ]


def write(path, record, messages, rng):
    """`messages` ((topic, log_time, bytes), in file order) and `record`, before them or after them,
    in a layout drawn from the ones the contract allows."""
    with open(path, "wb") as f:
        w = Writer(f, compression=rng.choice(list(CompressionType)), use_chunking=rng.random() < 0.7,
                   chunk_size=rng.choice([256, 1 << 20]))
        w.start()
        first = rng.random() < 0.5
        if first:
            w.add_metadata("ctdg.dataset", record)
        schema = w.register_schema("ctdg.Transition", "protobuf", schema_data())
        image = w.register_schema(frames.SCHEMA_NAME, "protobuf", frames.schema_data())
        channels = {TRANSITIONS_TOPIC: w.register_channel(TRANSITIONS_TOPIC, "protobuf", schema)}
        if any(topic == COUNTERFACTUALS_TOPIC for topic, _, _ in messages):
            channels[COUNTERFACTUALS_TOPIC] = w.register_channel(COUNTERFACTUALS_TOPIC, "protobuf", schema)
        if any(topic == FRAMES_TOPIC for topic, _, _ in messages):
            channels[FRAMES_TOPIC] = w.register_channel(FRAMES_TOPIC, "protobuf", image)
        if rng.random() < 0.3:
            w.add_message(w.register_channel("/other", "json", 0), log_time=0, publish_time=0, data=b"{}")
        for topic, log_time, data in messages:
            w.add_message(channels[topic], log_time=log_time, publish_time=0, data=data)
        if not first:
            w.add_metadata("ctdg.dataset", record)
        w.finish()


def numeric_case(path, rng, n):
    """Case `n`: edit `n` of those below, in turn, and another drawn at random one time in three;
    one dataset in three is an augmented one, whose counterfactuals the edits reach too."""
    record, ts = dict(NUMERIC), numeric_transitions(rng.randrange(1, 14))
    gs = counterfactuals(ts) if rng.random() < 1 / 3 else []

    def record_edit():
        key = rng.choice([*NUMERIC, "image_shape"])
        if rng.random() < 0.3:
            record.pop(key, None)
        else:
            record[key] = rng.choice(VALUES)

    def edits():
        return [record_edit, lambda: rng.shuffle(ts), *transition_edits(rng.choice(ts), rng),
                *(transition_edits(rng.choice(gs), rng) if gs else [])]
    turn = edits()
    turn[n % len(turn)]()
    if rng.random() < 1 / 3:
        rng.choice(edits())()
    write(path, record, [(topic, (t.index + 1) * 200_000_000, t.SerializeToString())
                         for topic, some in [(TRANSITIONS_TOPIC, ts), (COUNTERFACTUALS_TOPIC, gs)] for t in some], rng)


def png(kind, rng):
    """A 64x64 RGB PNG, or one the image dataset's record rules out."""
    from PIL import Image

    pixels = np.random.default_rng(rng.randrange(1 << 30)).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    image = {"rgb": Image.fromarray(pixels), "narrow": Image.fromarray(pixels[:, :32]),
             "grey": Image.fromarray(pixels[:, :, 0]), "rgba": Image.fromarray(np.dstack([pixels, pixels[:, :, :1]])),
             "palette": Image.fromarray(pixels).convert("P"),
             "16-bit": Image.fromarray(pixels[:, :, 0].astype(np.uint16) * 257)}.get(kind)
    if image is None:  # not a PNG at all
        return {"cut": png("rgb", rng)[:100], "garbage": b"not a png"}[kind]
    out = io.BytesIO()
    image.save(out, format="png")
    return out.getvalue()


def image_case(path, rng, n):
    """Frames 0..k and k transitions (transition i: stack [i-1, i], next frame i + 1), each frame
    written before the first transition naming it or all of them first; then case `n`'s edit of
    those below, in turn (the last edits nothing), and another drawn at random one time in three."""
    k = rng.randrange(1, 6)
    shots = [[i, png("rgb", rng), "png", str(i)] for i in range(k + 1)]
    ts = [ctdg_pb2.Transition(index=i, step=i, state_frames=[max(i - 1, 0), i], next_frame_id=i + 1, discrete_action=i % 3,
                              reward=-1.0) for i in range(k)]
    for t in ts[::2]:
        t.counterfactuals.add(discrete_action=(t.discrete_action + 1) % 3, next_frame_id=t.next_frame_id, reward=-1.0)
    order = rng.choice(["frames first", "interleaved"])
    for edit in [n % 15] + ([rng.randrange(15)] if rng.random() < 1 / 3 else []):
        t, shot = rng.choice(ts), rng.choice(shots)
        if edit == 0:
            shot[1] = png(rng.choice(["narrow", "grey", "rgba", "palette", "16-bit", "cut", "garbage"]), rng)
        elif edit == 1:
            shot[2] = "jpeg"
        elif edit == 2:
            shot[3] = rng.choice(["x", "-1", "01", " 1", "99", "1.0", str(2 ** 64)])
        elif edit == 3:
            shots.append(list(shot))  # its id written twice
        elif edit == 4:
            shots.remove(shot)
        elif edit == 5:
            t.state_frames.append(0)
        elif edit == 6:
            t.state_frames[0] = 77
        elif edit == 7:
            t.next_frame_id = 77
        elif edit == 8:
            t.state.extend([0.0, 0.0])
        elif edit == 9:
            t.next_frame.append(0.0)
        elif edit == 10:
            t.counterfactuals.add(discrete_action=2, next_frame_id=rng.choice([77, t.next_frame_id + 1]), reward=-1.0)
        elif edit == 11:
            t.reward = math.nan
        elif edit == 12:
            order = "transitions first"
        elif edit == 13:  # a frame no transition names, written last (ids are 64-bit)
            shots.append([k + 99, png("rgb", rng), "png", rng.choice([str(k + 99), str(2 ** 63), str(2 ** 64)])])
    frame_messages = [(FRAMES_TOPIC, 0, frames.CompressedImage(data=data, format=kind, frame_id=name).SerializeToString())
                      for _, data, kind, name in shots]
    messages = [(TRANSITIONS_TOPIC, (t.index + 1) * 200_000_000, t.SerializeToString()) for t in ts]
    if order == "frames first":
        messages = frame_messages + messages
    elif order == "transitions first":
        messages = messages + frame_messages
    else:  # each frame just before the first transition naming it, the rest at the end
        laid, written = [], 0
        for t, m in zip(ts, messages):
            while written < len(shots) and shots[written][0] <= t.next_frame_id:
                laid.append(frame_messages[written])
                written += 1
            laid.append(m)
        messages = laid + frame_messages[written:]
    write(path, IMAGE, messages, rng)


@pytest.mark.parametrize("states, cases", [("numeric", 160), ("image", 80)])
def test_both_halves_accept_and_refuse_the_same_datasets(tmp_path, states, cases):
    rng = random.Random(f"agreement {states}")
    outcomes = {"both accept": 0, "both refuse": 0}
    for n in range(cases):
        path, out = tmp_path / f"{n}.mcap", tmp_path / f"{n}.augmented.mcap"
        (numeric_case if states == "numeric" else image_case)(path, rng, n)
        try:
            read_dataset(path, frames=True)
            python = None
        except ValueError as e:
            python = str(e)
        command = ([ctdg_infer(), "eval", POLICY, path] if states == "numeric" else
                   [ctdg_infer(), "augment", IMAGE_MODEL, path, "-o", out, "--backend", "tract", "--factor", "2"])
        run = subprocess.run(command, capture_output=True, text=True)
        rust = run.stderr.strip() if run.returncode else None
        # Only a model can disagree with a record, and an empty dataset has nothing to evaluate.
        if rust and ("model `" in rust or "messages to evaluate on" in rust):
            continue
        assert (python is None) == (rust is None), f"case {n}: python_train: {python or 'accepted'}; " \
                                                   f"ctdg-infer: {rust or 'accepted'}"
        outcomes["both accept" if python is None else "both refuse"] += 1
        path.unlink()
        out.unlink(missing_ok=True)
    # The campaign reaches both answers.
    assert min(outcomes.values()) >= 5, outcomes
