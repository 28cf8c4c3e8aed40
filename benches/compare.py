"""Side-by-side: `ctdg-infer augment` against the same job done the Python way, on one machine.

The Python pipelines are what a user of the usual tools would write: read the MCAP with the
`mcap` library and decode `ctdg.Transition` with protobuf, draw `factor - 1` counterfactual
actions per observed transition with numpy (uniformly among the other discrete actions,
one-hot), run the model in batches of `--batch` rows, and write the augmented MCAP (every
input record copied, then the counterfactuals on `/ctdg/counterfactuals`). The model runs on
onnxruntime-python, or on PyTorch as a module that replays the ONNX graph's nodes with torch
ops on the file's own weights (checked against onnxruntime before anything is timed).

Every pipeline is timed from start to finished file (model loading included, Python imports
and process start-up excluded for Python; the whole process for `ctdg-infer`), `--repeats`
times in rounds of one run of each pipeline, median taken. Throughput is (observed + counterfactual) transitions written per second,
the definition of the `augment` summary line. torch, onnxruntime and ctdg-infer all get as many
threads as there are cores. Each output is checked (its messages per topic; in the first round,
ctdg-infer's first 1 024 counterfactuals against onnxruntime's outcomes of the transitions they
name), and ctdg-infer's own time is set against pure inference measured in the same round.

    .venv/bin/python benches/compare.py                       # 20 000 transitions, 3 repeats
    .venv/bin/python benches/compare.py --write benches/RESULTS.md
    .venv/bin/python benches/compare.py --smoke               # 300 transitions, 1 repeat
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import math
import os
import platform
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from onnx import numpy_helper

from ctdg_train import ctdg_pb2
from ctdg_train.dataset import schema_data

ROOT = Path(__file__).resolve().parent.parent
TRANSITIONS_TOPIC = "/ctdg/transitions"
COUNTERFACTUALS_TOPIC = "/ctdg/counterfactuals"
TARGETS = {"onnxruntime-python": 5.0, "PyTorch": 10.0}
CORES = len(os.sched_getaffinity(0))


# --- The model, two ways --------------------------------------------------------------------

class OrtModel:
    """onnxruntime-python on its CPU provider."""

    name = "onnxruntime-python"

    def __init__(self, path: Path):
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = CORES
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.model_id = self.session.get_modelmeta().custom_metadata_map["ctdg.model_id"]

    def __call__(self, state, next_state, action, cf_action):
        feeds = {"state": state, "next_state": next_state, "action": action, "cf_action": cf_action}
        cf_next_state, cf_reward = self.session.run(["cf_next_state", "cf_reward"], feeds)
        return cf_next_state, cf_reward


def _gemm(node, a, b, c=None):
    attrs = {attr.name: onnx.helper.get_attribute_value(attr) for attr in node.attribute}
    a = a.T if attrs.get("transA", 0) else a
    b = b.T if attrs.get("transB", 0) else b
    alpha, beta = attrs.get("alpha", 1.0), attrs.get("beta", 1.0)
    return alpha * (a @ b) if c is None else torch.addmm(c, a, b, beta=beta, alpha=alpha)


def _reshape(node, x, shape):
    allowzero = any(a.name == "allowzero" and a.i for a in node.attribute)
    dims = [x.shape[i] if d == 0 and not allowzero else d for i, d in enumerate(shape.tolist())]
    return x.reshape(dims)


def _axis(node, default):
    return next((a.i for a in node.attribute if a.name == "axis"), default)


# The ONNX operators of the shipped graphs, as torch ops.
TORCH_OPS = {
    "Gemm": _gemm,
    "MatMul": lambda node, a, b: a @ b,
    "Add": lambda node, a, b: a + b,
    "Sub": lambda node, a, b: a - b,
    "Mul": lambda node, a, b: a * b,
    "Div": lambda node, a, b: a / b,
    "Relu": lambda node, x: torch.relu(x),
    "Concat": lambda node, *xs: torch.cat(xs, dim=_axis(node, 0)),
    "Reshape": _reshape,
    "Flatten": lambda node, x: x.reshape(math.prod(x.shape[:_axis(node, 1)]), -1),
}


class OnnxReplay(torch.nn.Module):
    """The ONNX graph's nodes replayed in order as torch ops, on the file's initializers."""

    def __init__(self, path: Path):
        super().__init__()
        model = onnx.load(str(path))
        self.model_id = {p.key: p.value for p in model.metadata_props}["ctdg.model_id"]
        graph = model.graph
        unknown = sorted({n.op_type for n in graph.node} - TORCH_OPS.keys())
        if unknown:
            raise SystemExit(f"{path}: the torch replay has no translation for ONNX operators {unknown}")
        for i, init in enumerate(graph.initializer):
            self.register_buffer(f"w{i}", torch.from_numpy(numpy_helper.to_array(init).copy()))
        self.initializer_names = [init.name for init in graph.initializer]
        self.nodes = list(graph.node)
        self.outputs = [o.name for o in graph.output]

    def forward(self, **inputs):
        values = dict(zip(self.initializer_names, self.buffers()))
        values.update(inputs)
        for node in self.nodes:
            values[node.output[0]] = TORCH_OPS[node.op_type](node, *(values[i] for i in node.input))
        return [values[name] for name in self.outputs]


class TorchModel:
    """PyTorch on the CPU, in inference mode."""

    name = "PyTorch"

    def __init__(self, path: Path):
        torch.set_num_threads(CORES)
        self.module = OnnxReplay(path).eval()
        self.model_id = self.module.model_id
        self.output_names = self.module.outputs

    def __call__(self, state, next_state, action, cf_action):
        with torch.inference_mode():
            outputs = self.module(state=torch.from_numpy(state), next_state=torch.from_numpy(next_state),
                                  action=torch.from_numpy(action), cf_action=torch.from_numpy(cf_action))
        named = dict(zip(self.output_names, outputs))
        return named["cf_next_state"].numpy(), named["cf_reward"].numpy()


# --- The Python augment pipeline ------------------------------------------------------------

def observed_arrays(transitions, spec: dict[str, str]):
    """Observed transitions as the model reads them: state [N, N_S, D], next_frame [N, D], the
    discrete action [N], and the one-hot rows of the action space [A, A]."""
    one_hot = np.eye(int(spec["action_space"].split(":")[1]), dtype=np.float32)
    state = np.array([t.state for t in transitions], dtype=np.float32).reshape(len(transitions), int(spec["stack_len"]), -1)
    next_frame = np.array([t.next_frame for t in transitions], dtype=np.float32)
    return state, next_frame, np.array([t.discrete_action for t in transitions]), one_hot


def model_inputs(transitions, spec: dict[str, str], rng, per: int):
    """The model's inputs for `transitions`, each repeated once per counterfactual action drawn
    uniformly among the other discrete actions; returns (inputs, drawn actions [N, per])."""
    state, next_frame, observed, one_hot = observed_arrays(transitions, spec)
    draws = rng.integers(0, len(one_hot) - 1, size=(len(transitions), per))
    cf = draws + (draws >= observed[:, None])
    inputs = (np.repeat(state, per, axis=0), np.repeat(next_frame, per, axis=0),
              one_hot[np.repeat(observed, per)], one_hot[cf.ravel()])
    return inputs, cf


def python_augment(model_class, model_path: Path, data: Path, out: Path, factor: int, batch: int, seed: int):
    """Augments `data` into `out` the way a Python user would; returns (observed, counterfactual)."""
    model = model_class(model_path)
    model_id = model.model_id
    rng = np.random.default_rng(seed)
    per = factor - 1
    with open(data, "rb") as source, open(out, "wb") as sink:
        reader = make_reader(source)
        summary = reader.get_summary()
        # LZ4 chunks, as ctdg-infer writes them (the library's default is zstd, which costs more).
        writer = Writer(sink, compression=CompressionType.LZ4)
        writer.start(profile=reader.get_header().profile, library="benches/compare.py")
        # Copy the schemas, channels and metadata, then add the counterfactual channel.
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata)
                       for cid, c in summary.channels.items()}
        spec = None
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
            if record.name == "ctdg.dataset":
                spec = record.metadata
        if spec is None:
            raise SystemExit(f"{data}: no ctdg.dataset metadata record")
        cf_channel = writer.register_channel(COUNTERFACTUALS_TOPIC, "protobuf",
                                             writer.register_schema("ctdg.Transition", "protobuf", schema_data()))
        pending = []
        written = 0

        def flush():
            nonlocal written
            if not pending:
                return
            # Run the batch: each observed transition once per counterfactual action.
            inputs, cf = model_inputs([t for _, t in pending], spec, rng, per)
            cf_next, cf_reward = model(*inputs)
            if not (np.isfinite(cf_next).all() and np.isfinite(cf_reward).all()):
                raise SystemExit("the model returned non-finite values")
            # Write one counterfactual message per row, in source order.
            for i, (message, t) in enumerate(pending):
                for j in range(per):
                    row = i * per + j
                    generated = ctdg_pb2.Transition(
                        index=written, episode=t.episode, step=t.step, state=t.state,
                        next_frame=cf_next[row].tolist(), discrete_action=int(cf[i, j]),
                        reward=float(cf_reward[row, 0]), terminated=t.terminated, truncated=t.truncated,
                        origin=ctdg_pb2.COUNTERFACTUAL, source_index=t.index, generator=model_id)
                    writer.add_message(cf_channel, log_time=message.log_time, publish_time=message.publish_time,
                                       data=generated.SerializeToString(), sequence=written)
                    written += 1
            pending.clear()

        # Copy every message; gather observed transitions into batches of `batch` rows.
        observed_count = 0
        for _, channel, message in reader.iter_messages():
            writer.add_message(channel_ids[channel.id], log_time=message.log_time, publish_time=message.publish_time,
                               data=message.data, sequence=message.sequence)
            if channel.topic == TRANSITIONS_TOPIC:
                pending.append((message, ctdg_pb2.Transition.FromString(message.data)))
                observed_count += 1
                if len(pending) * per >= batch:
                    flush()
        flush()
        for attachment in reader.iter_attachments():
            writer.add_attachment(attachment.create_time, attachment.log_time, attachment.name,
                                  attachment.media_type, attachment.data)
        writer.add_metadata("ctdg.augmentation", {"model_id": model_id, "factor": str(factor), "seed": str(seed),
                                                  "backend": model.name, "observed": str(observed_count),
                                                  "counterfactuals": str(written), "tool": "benches/compare.py"})
        writer.finish()
    return observed_count, written


def count_messages(path: Path) -> dict[str, int]:
    """Messages per topic, from the file's summary."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}


# --- Timing ---------------------------------------------------------------------------------

@dataclass
class Row:
    pipeline: str
    seconds: list[float]
    transitions: int
    note: str = ""

    @property
    def median(self) -> float:
        return statistics.median(self.seconds)

    @property
    def rate(self) -> float:
        return self.transitions / self.median


def run_python(model_class, args, data: Path, work: Path, expected: int) -> tuple[float, int]:
    """One Python pipeline run: its seconds and the transitions it wrote."""
    out = work / "python.augmented.mcap"
    started = time.perf_counter()
    observed, generated = python_augment(model_class, args.model, data, out, args.factor, args.batch, args.seed)
    seconds = time.perf_counter() - started
    check_output(out, observed, expected, args.factor)
    out.unlink()
    return seconds, observed + generated


def ctdg_infer_command(backend: str, args, data: Path, work: Path) -> list[str]:
    return [str(args.ctdg_infer), "augment", str(args.model), str(data), "-o", str(work / "ctdg-infer.augmented.mcap"),
            "--factor", str(args.factor), "--seed", str(args.seed), "--batch", str(args.batch),
            "--backend", backend, "--threads", str(CORES)]


def run_ctdg_infer(command: list[str], args, expected: int, verify=None) -> tuple[float, int, int, int] | str:
    """One `ctdg-infer augment` run: its seconds, the transitions it wrote, the rate of its
    summary line and the model rows it computed; or the reason it cannot run here. With a
    `verify` model, its counterfactuals are checked against that model's (`check_values`)."""
    started = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, env=child_env())
    seconds = time.perf_counter() - started
    if result.returncode != 0:
        return result.stderr.strip().splitlines()[-1] if result.stderr.strip() else f"exit status {result.returncode}"
    match = re.search(r"(\d+) observed \+ (\d+) counterfactual .*, (\d+) model rows\) .* (\d+) transitions/s", result.stdout)
    observed, generated = int(match[1]), int(match[2])
    out = Path(command[command.index("-o") + 1])
    check_output(out, observed, expected, args.factor)
    if verify is not None:
        check_values(out, verify)
    out.unlink()
    return seconds, observed + generated, int(match[4]), int(match[3])


def check_values(out: Path, model, sample: int = 1024) -> None:
    """Recomputes an output's first `sample` counterfactuals with `model` from the observed
    transitions they name, so that a pipeline timed is also one that computes the model."""
    observed, generated = {}, []
    with open(out, "rb") as f:
        reader = make_reader(f)
        spec = next(m.metadata for m in reader.iter_metadata() if m.name == "ctdg.dataset")
        for _, channel, message in reader.iter_messages(topics=[TRANSITIONS_TOPIC, COUNTERFACTUALS_TOPIC]):
            t = ctdg_pb2.Transition.FromString(message.data)
            if channel.topic == TRANSITIONS_TOPIC:
                observed[t.index] = t
            elif len(generated) < sample:
                generated.append(t)
    state, next_frame, action, one_hot = observed_arrays([observed[g.source_index] for g in generated], spec)
    cf_next, cf_reward = model(state, next_frame, one_hot[action], one_hot[[g.discrete_action for g in generated]])
    written = np.array([g.next_frame for g in generated], dtype=np.float32), np.array([[g.reward] for g in generated], dtype=np.float32)
    for name, want, got in (("next_frame", cf_next, written[0]), ("reward", cf_reward, written[1])):
        if not np.allclose(got, want, rtol=1e-4, atol=1e-5):
            raise SystemExit(f"{out}: a counterfactual's {name} differs from the model's by {np.abs(got - want).max():.2e}")


def check_output(out: Path, observed: int, expected: int, factor: int) -> None:
    counts = count_messages(out)
    want = {TRANSITIONS_TOPIC: expected, COUNTERFACTUALS_TOPIC: expected * (factor - 1)}
    got = {topic: counts.get(topic, 0) for topic in want}
    if observed != expected or got != want:
        raise SystemExit(f"{out}: wrote {got}, expected {want}")


def time_inference(model, batch_inputs, repeats: int) -> float:
    """Rows per second of a model call on a full batch after a warm-up: rows over the calls'
    total time, as `ctdg-infer bench` counts them."""
    rows = len(batch_inputs[0])
    for _ in range(2):
        model(*batch_inputs)
    calls = []
    # Each repeat: at least 5 calls and at least a second of them.
    for _ in range(repeats):
        started, count = time.perf_counter(), 0
        while count < 5 or time.perf_counter() - started < 1.0:
            t = time.perf_counter()
            model(*batch_inputs)
            calls.append(time.perf_counter() - t)
            count += 1
    return rows * len(calls) / sum(calls)


def inference_batch(data: Path, rows: int, factor: int, seed: int):
    """A batch of `rows` model rows built from the dataset's first transitions, as the pipeline builds it."""
    with open(data, "rb") as f:
        reader = make_reader(f)
        spec = next(m.metadata for m in reader.iter_metadata() if m.name == "ctdg.dataset")
        transitions = []
        for _, _, message in reader.iter_messages(topics=[TRANSITIONS_TOPIC]):
            transitions.append(ctdg_pb2.Transition.FromString(message.data))
            if len(transitions) * (factor - 1) >= rows:
                break
    inputs, _ = model_inputs(transitions, spec, np.random.default_rng(seed), factor - 1)
    return tuple(np.ascontiguousarray(x[:rows]) for x in inputs)


# --- Inputs and environment -----------------------------------------------------------------

def child_env() -> dict[str, str]:
    """The environment for ctdg-infer: this Python's prefix as VIRTUAL_ENV, where it finds ONNX Runtime."""
    return {**os.environ, "VIRTUAL_ENV": os.environ.get("VIRTUAL_ENV", sys.prefix)}


def dataset(args, commands: list[str]) -> Path:
    """`--data`, or a collected Acrobot dataset cached in the temporary directory under a digest
    of ctdg_train's sources, so that a collector changed since is run again."""
    if args.data:
        return args.data
    cache = Path(tempfile.gettempdir()) / "ctdg-compare"
    cache.mkdir(exist_ok=True)
    sources = sorted((ROOT / "python_train/ctdg_train").rglob("*.py"))
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in sources)).hexdigest()[:12]
    path = cache / f"acrobot-{args.transitions}-seed3-{digest}.mcap"
    command = [sys.executable, "-m", "ctdg_train", "collect", "--env", "acrobot",
               "--transitions", str(args.transitions), "--seed", "3", "--out", str(path)]
    commands.append(shown(command, {str(path): "DATA"}) + "   # once per version of ctdg_train, then cached")
    if not path.exists():
        partial = path.with_suffix(".partial")
        print(f"collecting {args.transitions} transitions into {path}", file=sys.stderr)
        subprocess.run([*command[:-1], str(partial)], check=True, stderr=subprocess.DEVNULL)
        os.replace(partial, path)
    return path


def shown_path(path: Path) -> str:
    """A path as the report shows it: relative to the repository where it lies inside it, else
    its name alone (a file of this machine's temporary directory, an executable elsewhere)."""
    path = Path(os.path.abspath(path))
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else path.name


def shown(command: list[str], placeholders: dict[str, str]) -> str:
    """A command line as the report shows it, the same on every machine (it runs from the
    repository's root): the arguments `placeholders` names by their placeholder, other paths
    as `shown_path` shows them."""
    return shlex.join(placeholders.get(arg) or (shown_path(Path(arg)) if os.path.isabs(arg) else arg) for arg in command)


def cpu_model() -> str:
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    except FileNotFoundError:
        return platform.processor() or "unknown"
    return next((line.split(":", 1)[1].strip() for line in lscpu.splitlines() if line.startswith("Model name")), "unknown")


def bench_command(args, backend: str, rows: int, seconds: float) -> list[str]:
    return [str(args.ctdg_infer), "bench", str(args.model), "--batch", str(rows), "--backend", backend,
            "--threads", str(CORES), "--seconds", str(seconds), "--json"]


def run_bench(command: list[str]) -> dict | str:
    """`ctdg-infer bench`'s JSON report, or its error."""
    result = subprocess.run(command, capture_output=True, text=True, env=child_env())
    return json.loads(result.stdout) if result.returncode == 0 else result.stderr.strip()


def pure_rate(args, backend: str, rows: int) -> float | None:
    """Rows per second of `ctdg-infer bench --backend BACKEND` at `rows` rows, taken beside each
    round's `augment` runs so that an augment's own time is set against inference of the same
    minutes (a VM's host drifts); None where the backend does not run here."""
    report = run_bench(bench_command(args, backend, rows, 0.2 if args.smoke else 1.0))
    return None if isinstance(report, str) else report["results"][0]["measurement"]["rows_per_second"]


def ctdg_infer_bench(args, rows: int, commands: list[str]) -> list[tuple[str, float | None, str]]:
    """`ctdg-infer bench` at the same batch size, every backend that opens here; or why not."""
    name = "ctdg-infer bench"
    if subprocess.run([str(args.ctdg_infer), "bench", "--help"], capture_output=True).returncode != 0:
        return [(name, None, f"not measured: `{args.ctdg_infer.name} bench --help` fails (this build has no `bench` command)")]
    command = bench_command(args, "all", rows, 1.0 if args.smoke else 3.0)
    commands.append(shown(command, {}))
    report = run_bench(command)
    if isinstance(report, str):
        return [(name, None, f"failed: {report}")]

    def shares(r: dict) -> str:
        # `bench` gives no share where it has none: a GPU's rows, a model whose FLOPs are not
        # counted, or a peak whose clock is unknown.
        of_peak, of_ceiling = r["share_of_peak"], r["share_of_ceiling"]
        if r["measurement"]["backend"] == "ort-cuda":
            return "on the GPU: no share of the CPU's peak or best MatMul"
        if of_ceiling is None:
            return "FLOPs not counted"
        peak = (f"{100 * of_peak:.0f}% of the {report['peak']['gflops']:.1f} GFLOP/s peak it computed"
                if of_peak is not None else "no computed peak (the clock is unknown)")
        return f"{peak}, {100 * of_ceiling:.0f}% of the best MatMul it measured ({report['ceiling']['gflops']:.1f} GFLOP/s)"

    measured = [(f"ctdg-infer bench --backend {r['measurement']['backend']}", r["measurement"]["rows_per_second"], shares(r))
                for r in report["results"]]
    # A reason may name the ONNX Runtime library by its path: the repository's, as relative.
    return measured + [(name, None, f"skipped {s['backend']} from batch {s['from_batch']}: {s['why'].replace(f'{ROOT}/', '')}")
                       for s in report["skipped"]]


# --- Report ---------------------------------------------------------------------------------

def report(args, data: Path, observed: int, rows: list[Row], unavailable: dict[str, str],
           inference: list[tuple[str, float | None, str]], batch_rows: int, load: list[tuple[float, float, float]],
           commands: list[str], reported: dict[str, list[int]], model_rows: dict[str, int],
           pure: dict[str, list[float | None]]) -> str:
    lines = [
        "## Side-by-side comparison",
        "",
        f"Generated by `benches/compare.py`{' (smoke mode: numbers not meaningful)' if args.smoke else ''}.",
        "",
        f"- Machine: {cpu_model()}, {CORES} cores ({os.cpu_count()} logical CPUs online), {platform.system()} {platform.release()}",
        f"- Date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"- Versions: Python {platform.python_version()}, onnxruntime {onnxruntime.__version__}, "
        f"torch {torch.__version__}, numpy {np.__version__}",
        f"- Threads: torch.set_num_threads({CORES}), onnxruntime intra_op_num_threads={CORES}, "
        f"ctdg-infer --threads {CORES}",
        f"- Model: `{shown_path(args.model)}`; data (DATA below): `{shown_path(data)}` ({observed} observed transitions); factor {args.factor}, "
        f"batch {args.batch} rows, median of {args.repeats} run(s)",
        f"- Load average (1, 5, 15 min) before the run: {', '.join(f'{x:.2f}' for x in load[0])}; after: "
        f"{', '.join(f'{x:.2f}' for x in load[1])} (0 before on an idle machine, about {CORES} after from this script alone; "
        f"more means other work shared the cores)",
        "",
        "### End-to-end augment",
        "",
        "Wall-clock seconds from start to finished file (Python: model loading included, imports excluded; "
        "ctdg-infer: the whole process), and (observed + counterfactual) transitions written per second.",
        "",
        "| pipeline | seconds (median) | transitions/s | note |",
        "|---|---:|---:|---|",
    ]
    for row in rows:
        lines.append(f"| {row.pipeline} | {row.median:.2f} | {row.rate:,.0f} | {row.note} |")
    for pipeline, why in unavailable.items():
        lines.append(f"| {pipeline} | | | not available: {why} |")
    lines += ["", "| ratio | measured | target | |", "|---|---:|---:|---|"]
    python_rows = {r.pipeline.removeprefix("Python + "): r for r in rows if r.pipeline.startswith("Python")}
    for ours in (r for r in rows if r.pipeline.startswith("ctdg-infer")):
        backend = ours.pipeline.split()[-1]
        for name, target in TARGETS.items():
            ratio = ours.rate / python_rows[name].rate
            verdict = "met" if ratio >= target else "**not met**"
            lines.append(f"| ctdg-infer ({backend}) / Python + {name} | {ratio:.1f}x | >= {target:.0f}x | {verdict} |")
    # The Python pipelines compute a row per counterfactual; ctdg-infer one per distinct action
    # drawn. Their time with ctdg-infer's rows: less the rows saved, at their pure-inference rate.
    shared = max(model_rows.values(), default=None)
    python_rates = {name.split(" (")[0]: rate for name, rate, _ in inference if rate is not None}
    if shared is not None and shared < observed * (args.factor - 1):
        saved = observed * (args.factor - 1) - shared
        best = max((r for r in rows if r.pipeline.startswith("ctdg-infer")), key=lambda r: r.rate)
        fairer = []
        for name, row in python_rows.items():
            seconds = row.median - saved / python_rates[name]
            fairer.append(f"Python + {name} about {seconds:.2f} s, {best.rate / (row.transitions / seconds):.1f}x "
                          f"for {best.pipeline.removeprefix('ctdg-infer augment ')}")
        lines += ["", f"The Python pipelines compute {observed * (args.factor - 1):,} model rows, a row per counterfactual; "
                  f"ctdg-infer {shared:,}, counterfactuals that drew the same action sharing one. With ctdg-infer's rows "
                  f"(the {saved:,} saved at each one's pure-inference rate below): {'; '.join(fairer)}."]
    lines += ["", f"### Pure inference, batch {batch_rows} rows", "", "| engine | rows/s | note |", "|---|---:|---|"]
    for name, rate, note in inference:
        lines.append(f"| {name} | {'' if rate is None else f'{rate:,.0f}'} | {note} |")
    # What no pipeline can beat: the model's rows at the fastest inference measured here.
    fastest = max(rate for _, rate, _ in inference if rate is not None)
    floor = observed * (args.factor - 1) / fastest
    bounds = ", ".join(f"{row.median / floor:.1f}x {row.pipeline}" for row in rows if row.pipeline.startswith("Python"))
    lines += ["", f"Inference floor: the {observed * (args.factor - 1):,} model rows of one augment take {floor:.2f} s "
              f"at the fastest rate above ({fastest:,.0f} rows/s). A Python pipeline spending no time outside the model "
              f"would reach at most {bounds}."]
    # ctdg-infer computes fewer rows where counterfactuals share them: its own floor, against
    # inference measured in each round beside its runs, at batch_rows rows (augment's first and
    # last batches are smaller, and slower per row: the floor is a little low, the overheads a
    # little high).
    lines += ["", f"Against pure inference of the rows it computed, at `ctdg-infer bench`'s rate for {batch_rows} rows "
              "taken in the same round (median of the rounds, their range in brackets):", ""]

    def over(ratios):
        percents = [100 * (r - 1) for r in ratios]
        return f"{statistics.median(percents):+.0f} % [{min(percents):+.0f}, {max(percents):+.0f}]"

    for row in rows:
        backend = row.pipeline.removeprefix("ctdg-infer augment --backend ")
        if backend not in model_rows:
            continue
        rounds = [(row.transitions / own, model_rows[backend] / rate, whole)
                  for own, rate, whole in zip(reported[backend], pure[backend], row.seconds) if rate]
        if not rounds:
            continue
        lines.append(f"- `{backend}`: {model_rows[backend]:,} model rows, {statistics.median(p for _, p, _ in rounds):.3f} s "
                     f"of pure inference; its own time {over([own / p for own, p, _ in rounds])}, "
                     f"the whole process {over([whole / p for _, p, whole in rounds])}")
    lines += ["", "### Commands", "", "OUT: a file in a temporary directory, removed after each run.", "", "```sh"]
    lines += commands
    lines += ["```", ""]
    return "\n".join(lines)


def write_results(path: Path, section: str) -> None:
    """Puts the comparison into `path` in place of its "Side-by-side comparison" section, leaving
    every other section as it is; a new file gets a title and a section for `ctdg-infer bench`."""
    heading = "## Side-by-side comparison"
    if not path.exists():
        path.write_text("# Benchmarks\n\n" + section + "\n## ctdg-infer bench\n\n(to be filled from `ctdg-infer bench`)\n")
        return
    text = path.read_text()
    at = text.find(heading)
    if at < 0:
        path.write_text(text.rstrip("\n") + "\n\n" + section)
        return
    # The section runs to the next level-2 heading, or to the end.
    after = text.find("\n## ", at + len(heading))
    path.write_text(text[:at] + section + ("\n" + text[after + 1:] if after >= 0 else ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=ROOT / "models/acrobot/s-ctdg.onnx")
    parser.add_argument("--data", type=Path, help="input MCAP (default: collect --transitions of Acrobot, seed 3, cached)")
    parser.add_argument("--transitions", type=int, default=20000, help="transitions to collect without --data")
    parser.add_argument("--ctdg-infer", type=Path,
                        default=Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release/ctdg-infer")
    parser.add_argument("--factor", type=int, default=4)
    parser.add_argument("--batch", type=int, default=4096, help="model rows per batch")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="runs of each pipeline; the median is reported")
    parser.add_argument("--smoke", action="store_true", help="a quick check that everything runs: 300 transitions, 1 repeat")
    parser.add_argument("--write", type=Path, metavar="RESULTS.md", help="also write the report into this file")
    args = parser.parse_args()
    if args.smoke:
        args.transitions, args.repeats = 300, 1
    if not args.ctdg_infer.exists():
        raise SystemExit(f"{args.ctdg_infer} does not exist: build it with `cargo build --release`, or pass --ctdg-infer")
    load = [os.getloadavg()]
    commands = [shown([sys.executable, *sys.argv], {})]
    data = dataset(args, commands)
    observed = count_messages(data)[TRANSITIONS_TOPIC]

    # Check the torch replay against onnxruntime before timing anything.
    batch_inputs = inference_batch(data, args.batch, args.factor, args.seed)
    ort_model, torch_model = OrtModel(args.model), TorchModel(args.model)
    difference = max(float(np.abs(a - b).max()) for a, b in zip(ort_model(*batch_inputs), torch_model(*batch_inputs)))
    if difference > 1e-4:
        raise SystemExit(f"the torch replay differs from onnxruntime by {difference:.2e} (> 1e-4)")
    print(f"torch replay matches onnxruntime: max |difference| {difference:.1e}", file=sys.stderr)

    # Pure inference at the pipeline's batch size (smaller if the dataset is).
    batch_rows = len(batch_inputs[0])
    inference = [(name, time_inference(model, batch_inputs, args.repeats), "") for name, model in
                 (("onnxruntime-python (CPUExecutionProvider)", ort_model), ("PyTorch (CPU, inference mode)", torch_model))]
    inference += ctdg_infer_bench(args, batch_rows, commands)

    # The end-to-end pipelines, each --repeats times, in rounds of one run of each, so that a
    # machine whose speed drifts (a VM's host) slows every pipeline alike.
    backends = ("tract", "dense", "ort-cpu")
    seconds: dict[str, list[float]] = {}
    written: dict[str, int] = {}
    reported: dict[str, list[int]] = {backend: [] for backend in backends}
    pure: dict[str, list[float | None]] = {backend: [] for backend in backends}
    model_rows: dict[str, int] = {}
    unavailable = {}
    with tempfile.TemporaryDirectory(prefix="ctdg-compare-") as work:
        work = Path(work)
        commands_of = {backend: ctdg_infer_command(backend, args, data, work) for backend in backends}
        placeholders = {str(data): "DATA", str(work / "ctdg-infer.augmented.mcap"): "OUT"}
        commands += [shown(command, placeholders) for command in commands_of.values()]
        for round in range(args.repeats):
            print(f"round {round + 1} of {args.repeats}", file=sys.stderr)
            for model_class in (OrtModel, TorchModel):
                name = f"Python + {model_class.name}"
                took, written[name] = run_python(model_class, args, data, work, observed)
                seconds.setdefault(name, []).append(took)
            for backend in backends:
                name = f"ctdg-infer augment --backend {backend}"
                if name in unavailable:
                    continue
                result = run_ctdg_infer(commands_of[backend], args, observed, ort_model if round == 0 else None)
                if isinstance(result, str):
                    if backend == "tract":
                        raise SystemExit(f"ctdg-infer --backend tract failed: {result}")
                    unavailable[name] = result
                    seconds.pop(name, None)
                    continue
                took, written[name], rate, model_rows[backend] = result
                seconds.setdefault(name, []).append(took)
                reported[backend].append(rate)
                pure[backend].append(pure_rate(args, backend, batch_rows))
    rows = []
    for name in seconds:
        backend = name.removeprefix("ctdg-infer augment --backend ")
        note = (f"{statistics.median(reported[backend]):,.0f}/s by its own summary line (excludes start-up and the "
                f"validation pass)") if backend in reported else ""
        rows.append(Row(name, seconds[name], written[name], note))

    load.append(os.getloadavg())
    section = report(args, data, observed, rows, unavailable, inference, batch_rows, load, commands, reported, model_rows, pure)
    print(section)
    if args.write:
        write_results(args.write, section)
        print(f"wrote {args.write}", file=sys.stderr)


if __name__ == "__main__":
    main()
