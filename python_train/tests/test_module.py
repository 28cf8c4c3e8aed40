"""The Python module ctdg_infer (crates/ctdg-infer-py): the Rust library from Python.

`Counterfactual.generate` against onnxruntime-python on every shipped counterfactual model (numeric
and image) and on an exported dynamics model (the one with `cf_terminated`); `augment` against
the command line's output, byte for byte; `Policy` against onnxruntime; `eval` against the
command line, its offline report against one computed here from the dataset and onnxruntime, and
its rollouts against Gymnasium's; the exceptions on bad arrays and files; the GIL released during
`augment`; a model used in a child forked after it ran; the type stubs against the module.
"""

import ast
import errno
import inspect
import json
import os
import pathlib
import re
import subprocess
import sys
import threading
import time
import types

import ctdg_infer
import numpy as np
import onnxruntime as ort
import pytest

from ctdg_train.__main__ import main as cli
from conftest import ctdg_infer as ctdg_infer_cli

REPO = pathlib.Path(__file__).resolve().parents[2]
MODELS = REPO / "models"
ACROBOT = MODELS / "acrobot/s-ctdg.onnx"
DEMO = MODELS / "acrobot/demo.mcap"
COUNTERFACTUAL_MODELS = sorted(
    str(p.relative_to(MODELS)) for p in MODELS.glob("*/*.onnx")
    if ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).get_modelmeta()
    .custom_metadata_map["ctdg.kind"] == "counterfactual")
POLICIES = ["acrobot/cql.onnx", "diabetes/d3qn.onnx", "halfcheetah/td3.onnx", "ant/td3bc.onnx"]


def session(path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def random_inputs(model: ctdg_infer.Counterfactual, rows: int, seed: int) -> dict[str, np.ndarray]:
    """Inputs of the contract's kinds: pixels in [0, 1] for images, values about the data's
    scale for numeric states, one-hot discrete actions or box actions within [low, high]."""
    rng = np.random.default_rng(seed)
    shapes, meta = model.input_shapes, model.metadata
    image = meta["ctdg.state_kind"] == "image"
    frames = {name: (rng.random((rows, *shapes[name])) if image else rng.normal(size=(rows, *shapes[name])))
              .astype(np.float32) for name in ("state", "next_state")}
    kind, n, *bounds = meta["ctdg.action_space"].split(":")
    if kind == "discrete":
        one_hot = np.eye(int(n), dtype=np.float32)
        actions = {name: one_hot[rng.integers(int(n), size=rows)] for name in ("action", "cf_action")}
    else:
        low, high = map(float, bounds)
        actions = {name: rng.uniform(low, high, size=(rows, int(n))).astype(np.float32) for name in ("action", "cf_action")}
    return frames | actions


@pytest.fixture(scope="module")
def dynamics_model(tmp_path_factory, dataset_path):
    """A short dynamics run exported: a counterfactual graph with the optional `cf_terminated`."""
    out = tmp_path_factory.mktemp("module-dynamics")
    cli(["dynamics", "--data", str(dataset_path), "--out", str(out / "run"), "--iterations", "50",
         "--eval-every", "50", "--val-fraction", "0.3"])
    cli(["export", "--run", str(out / "run"), "--out", str(out / "dynamics.onnx")])
    return out / "dynamics.onnx"


def check_generate(path, backend: str):
    model = ctdg_infer.Counterfactual(path, backend=backend)
    # `auto` finds the onnxruntime wheel of this interpreter, or, on a CPU with AVX2 + FMA or
    # AVX-512, takes the batched dense engine for a graph of wide products (the backend layer's
    # `auto` rule).
    if backend != "auto":
        assert model.backend == backend, model.backend_reason
    elif model.backend == "dense":
        assert "columns wide on average, at least 256" in model.backend_reason, model.backend_reason
    else:
        assert model.backend in ("ort-cpu", "ort-cuda"), model.backend_reason
    rows = 8 if model.metadata["ctdg.state_kind"] == "image" else 257
    inputs = random_inputs(model, rows, seed=len(str(path)))
    reference = session(path)
    names = [o.name for o in reference.get_outputs() if o.name != "noise"]
    expected = dict(zip(names, reference.run(names, inputs)))
    got = model.generate(**inputs)
    np.testing.assert_allclose(got.cf_next_state, expected["cf_next_state"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got.cf_reward, expected["cf_reward"][:, 0], rtol=1e-4, atol=1e-4)
    if "cf_terminated" in expected:
        np.testing.assert_allclose(got.cf_terminated, expected["cf_terminated"][:, 0], rtol=1e-4, atol=1e-5)
    else:
        assert got.cf_terminated is None
    assert got.cf_next_state.dtype == np.float32 and got.cf_next_state.flags.c_contiguous


@pytest.mark.parametrize("backend", ["auto", "tract", "dense"])
@pytest.mark.parametrize("name", COUNTERFACTUAL_MODELS)
def test_generate_matches_onnxruntime_on_the_shipped_models(name, backend):
    if backend == "dense" and "image" in name:
        with pytest.raises(ctdg_infer.Error, match="backend dense: not a dense graph"):
            ctdg_infer.Counterfactual(MODELS / name, backend="dense")
        return
    check_generate(MODELS / name, backend)


@pytest.mark.parametrize("backend", ["auto", "tract", "dense"])
def test_generate_matches_onnxruntime_with_cf_terminated(dynamics_model, backend):
    assert "cf_terminated" in [o.name for o in session(dynamics_model).get_outputs()]
    check_generate(dynamics_model, backend)


def test_generate_reads_its_inputs_in_place_and_takes_any_batch():
    """A batch of one and an empty batch work; the inputs are untouched; each call's outputs are
    new arrays (a later call does not overwrite an earlier result)."""
    model = ctdg_infer.Counterfactual(ACROBOT, backend="dense")
    inputs = random_inputs(model, 3, seed=1)
    before = {k: v.copy() for k, v in inputs.items()}
    first = model.generate(**inputs)
    kept = first.cf_next_state.copy()
    model.generate(**random_inputs(model, 3, seed=2))
    np.testing.assert_array_equal(first.cf_next_state, kept)
    for k in inputs:
        np.testing.assert_array_equal(inputs[k], before[k])
    one = model.generate(**{k: v[:1] for k, v in inputs.items()})
    np.testing.assert_allclose(one.cf_next_state, first.cf_next_state[:1], rtol=1e-5, atol=1e-6)
    empty = model.generate(**{k: v[:0] for k, v in inputs.items()})
    assert empty.cf_next_state.shape == (0, 6) and empty.cf_reward.shape == (0,)


def test_a_model_opened_before_a_fork_runs_in_the_child():
    """The dense engine's worker threads, started by a run that splits its batch, are not in a
    child forked after it (as `multiprocessing` forks on Linux): the child starts its own, and its
    batch gives the parent's outputs instead of waiting on threads it does not have."""
    model = ctdg_infer.Counterfactual(ACROBOT, backend="dense", threads=2)
    inputs = random_inputs(model, 512, seed=3)
    expected = model.generate(**inputs).cf_next_state
    pid = os.fork()
    if pid == 0:
        try:
            same = np.array_equal(model.generate(**inputs).cf_next_state, expected)
            os._exit(0 if same else 1)
        except BaseException:
            os._exit(2)
    deadline = time.monotonic() + 60
    while (done := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    if done[0] == 0:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail("the forked child's batch did not finish in 60 s")
    assert os.waitstatus_to_exitcode(done[1]) == 0


def test_generate_refuses_wrong_dtypes_shapes_and_layouts_naming_both():
    model = ctdg_infer.Counterfactual(ACROBOT, backend="dense")
    good = random_inputs(model, 5, seed=0)
    cases = [
        ("state", good["state"].astype(np.float64), TypeError, r"state: expected float32, got float64"),
        ("next_state", good["next_state"].tolist(), TypeError, r"next_state: expected a numpy float32 array of shape \[B, 6\], got list"),
        ("state", good["state"].reshape(5, 12), ValueError, r"state: expected shape \[B, 2, 6\], got \[5, 12\]"),
        ("action", np.zeros((5, 2), np.float32), ValueError, r"action: expected shape \[B, 3\], got \[5, 2\]"),
        ("cf_action", np.zeros((5, 6), np.float32)[:, ::2], ValueError, r"cf_action: expected a C-contiguous array"),
        ("cf_action", good["cf_action"][:4], ValueError, r"cf_action has 4 rows and state 5"),
        # A view one byte into a buffer: contiguous, but not where a float32 may be read.
        ("action", np.frombuffer(bytes(5 * 3 * 4 + 1), np.float32, count=15, offset=1).reshape(5, 3), ValueError,
         r"action: expected an array aligned for float32"),
    ]
    # A mask the engines would not see: the values under it would be computed on as data.
    masked = np.ma.masked_array(good["state"], mask=np.zeros_like(good["state"], bool))
    cases.append(("state", masked, TypeError, r"state: expected a plain numpy array, got a masked array"))
    for name, bad, error, message in cases:
        with pytest.raises(error, match=message):
            model.generate(**(good | {name: bad}))
    # Non-finite values: engines differ on NaN, so none is given one, and none comes back.
    nan = good["next_state"].copy()
    nan[2, 1] = np.nan
    with pytest.raises(ValueError, match="next_state: row 2 holds the non-finite value NaN"):
        model.generate(**(good | {"next_state": nan}))
    huge = {k: np.full_like(good[k], 3e38) for k in ("state", "next_state")}  # finite, past float32 once scaled
    with pytest.raises(ctdg_infer.Error, match="the model's outputs for row 0 hold a non-finite value"):
        model.generate(**(good | huge))


def test_errors_are_python_exceptions_with_the_library_message(tmp_path):
    # As Python's own: OSError(errno, strerror, filename), the errno's text once.
    with pytest.raises(FileNotFoundError) as raised:
        ctdg_infer.Counterfactual(tmp_path / "absent.onnx")
    e = raised.value
    assert (e.errno, e.strerror, e.filename) == (errno.ENOENT, os.strerror(errno.ENOENT), str(tmp_path / "absent.onnx"))
    assert str(e) == f"[Errno {errno.ENOENT}] {os.strerror(errno.ENOENT)}: '{tmp_path / 'absent.onnx'}'"
    (tmp_path / "garbage.onnx").write_bytes(b"\x08\x07 this is not protobuf" * 10)
    with pytest.raises(ctdg_infer.Error, match="not an ONNX model"):
        ctdg_infer.Counterfactual(tmp_path / "garbage.onnx")
    with pytest.raises(ctdg_infer.Error, match="`ctdg.kind` is `policy`, not `counterfactual`"):
        ctdg_infer.Counterfactual(MODELS / "acrobot/cql.onnx")
    with pytest.raises(ctdg_infer.Error, match="`ctdg.kind` is `counterfactual`, not `policy`"):
        ctdg_infer.Policy(ACROBOT)
    with pytest.raises(ValueError, match="unknown backend `cuda`"):
        ctdg_infer.Counterfactual(ACROBOT, backend="cuda")
    with pytest.raises(ValueError, match="name the backend too"):
        ctdg_infer.Policy(MODELS / "acrobot/cql.onnx", threads=2)

    out = tmp_path / "out.mcap"
    with pytest.raises(ctdg_infer.Error, match="model and dataset disagree: .*state_dim"):
        ctdg_infer.augment(MODELS / "halfcheetah/s-ctdg.onnx", DEMO, out)
    # The command line's bounds hold for Python's ints too, in its words, before anything is
    # opened: negative ones and ones past 64 bits alike (not OverflowError). The files and the
    # environment named would be refused next.
    absent, cql = tmp_path / "absent.onnx", MODELS / "acrobot/cql.onnx"
    nowhere = tmp_path / "absent.mcap"
    int_cases = [
        (lambda v: ctdg_infer.augment(ACROBOT, nowhere, out, factor=v), "factor", "1..=4294967295", [0, -1, 2**32]),
        (lambda v: ctdg_infer.augment(ACROBOT, nowhere, out, seed=v), "seed", "0..=18446744073709551615", [-1, 2**64]),
        (lambda v: ctdg_infer.augment(ACROBOT, nowhere, out, batch=v), "batch", "1..=65536", [0, -1, 65_537]),
        (lambda v: ctdg_infer.augment(ACROBOT, nowhere, out, frame_cache=v), "frame_cache", "1..=1048576", [0, 2**40]),
        (lambda v: ctdg_infer.augment(ACROBOT, nowhere, out, threads=v), "threads", "1..=1024", [0, -1]),
        (lambda v: ctdg_infer.Counterfactual(absent, threads=v), "threads", "1..=1024", [0, -1, 10**6, 2**100]),
        (lambda v: ctdg_infer.Policy(absent, backend="tract", threads=v), "threads", "1..=1024", [-1]),
        (lambda v: ctdg_infer.eval(cql, env="pendulum", episodes=v), "episodes", "1..=10000000", [0, -1, 10_000_001]),
        (lambda v: ctdg_infer.eval(cql, env="pendulum", parallel=v), "parallel", "1..=65536", [0, 65_537]),
        (lambda v: ctdg_infer.eval(cql, env="pendulum", seed=v), "seed", "0..=18446744073709551615", [-1]),
        (lambda v: ctdg_infer.eval(cql, env="pendulum", threads=v), "threads", "1..=1024", [-1]),
    ]
    for call, name, bounds, values in int_cases:
        for value in values:
            # pytest matches the notes too, where pyo3 adds "while processing 'NAME'".
            with pytest.raises(ValueError, match=f"^{name}={value} is outside {re.escape(bounds)}(\n|$)"):
                call(value)
    with pytest.raises(TypeError, match="cannot be interpreted as an integer"):
        ctdg_infer.augment(ACROBOT, nowhere, out, factor=2.0)
    with pytest.raises(TypeError, match="^model: expected a path or a ctdg_infer.Counterfactual, got int$"):
        ctdg_infer.augment(3, DEMO, out)
    with pytest.raises(FileNotFoundError, match="absent.mcap"):
        ctdg_infer.augment(ACROBOT, tmp_path / "absent.mcap", out)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(DEMO.read_bytes()[:50_000])
    with pytest.raises(ctdg_infer.Error, match="truncated.mcap"):
        ctdg_infer.augment(ACROBOT, truncated, out)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]

    with pytest.raises(ValueError, match="unknown environment `pendulum`"):
        ctdg_infer.eval(MODELS / "acrobot/cql.onnx", env="pendulum", episodes=1)
    with pytest.raises(ValueError, match="noise: `loud` is neither `none` nor"):
        ctdg_infer.eval(MODELS / "acrobot/cql.onnx", noise="loud", episodes=1)


def run_cli(*args: str) -> str:
    run = subprocess.run([str(ctdg_infer_cli()), *args], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return run.stdout


def test_augment_keeps_a_python_writers_partial_file_and_removes_a_dead_ones(tmp_path):
    """One rule for both halves: a partial file is stale when no writer holds its lock."""
    from ctdg_train.dataset import DatasetWriter, read_dataset

    out = tmp_path / "out.mcap"
    dead = tmp_path / ".out.mcap.1.partial"  # process 1 lives, but holds no lock on it
    dead.write_bytes(b"half a file")
    writer = DatasetWriter(out, read_dataset(DEMO).metadata)
    live = [p for p in tmp_path.iterdir() if p != dead]
    ctdg_infer.augment(ACROBOT, DEMO, out, factor=2, backend="tract", threads=1)
    assert sorted(tmp_path.iterdir()) == sorted([*live, out])
    writer.close()
    assert sorted(tmp_path.iterdir()) == [out] and len(read_dataset(out)) == 0


def test_augment_takes_an_image_dataset_written_frames_first(tmp_path):
    """§1.3 asks only that a frame come before the transitions naming it: a writer may put every
    frame first, here followed by 500 frames no transition names. The default frame cache holds what
    the transitions reach, and the counterfactuals are those of the demo as shipped."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from ctdg_train.frames import compressed_image, encode_png

    model, shipped = MODELS / "acrobot/s-ctdg-image.onnx", MODELS / "acrobot/demo-images.mcap"
    frames_first = tmp_path / "frames-first.mcap"
    with open(shipped, "rb") as f, open(frames_first, "wb") as out:
        reader, writer = make_reader(f), Writer(out)
        writer.start()
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        messages = list(reader.iter_messages(log_time_order=False))
        schemas, channels = {}, {}
        for schema, channel, _ in messages:
            if channel.id not in channels:
                if schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
        frames_channel = next(channels[c.id] for _, c, _ in messages if c.topic == "/ctdg/frames")
        unnamed = encode_png(np.zeros((64, 64, 3), np.uint8))
        for frames in (True, False):
            for _, channel, m in messages:
                if (channel.topic == "/ctdg/frames") == frames:
                    writer.add_message(channels[channel.id], m.log_time, m.data, m.publish_time, m.sequence)
            for k in range(500 if frames else 0):
                writer.add_message(frames_channel, 0, compressed_image(10_000 + k, unnamed, 0).SerializeToString(), 0, k)
        writer.finish()
    reach = json.loads(run_cli("inspect", "--json", str(frames_first)))["frame_reach"]
    assert reach["frames"] == reach["reach"] == 1101
    generated = []
    for data in (shipped, frames_first):
        ctdg_infer.augment(model, data, tmp_path / "out.mcap", factor=2, backend="tract", threads=1)
        with open(tmp_path / "out.mcap", "rb") as f:
            generated.append([m.data for _, c, m in make_reader(f).iter_messages(log_time_order=False)
                              if c.topic.startswith("/ctdg/counterfactual")])
    assert len(generated[0]) == 2 * 200 and generated[0] == generated[1]


def test_augment_takes_frame_ids_from_2_63_up(tmp_path):
    """Frame ids are any uint64 (§1.3): where a dataset's reach 2^63, where augment writes its
    generated frames by default, those go above its largest instead. The counterfactuals are
    the shipped demo's, renumbered."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from ctdg_train import ctdg_pb2
    from ctdg_train.frames import CompressedImage

    model, shipped = MODELS / "acrobot/s-ctdg-image.onnx", MODELS / "acrobot/demo-images.mcap"
    high, shift = tmp_path / "high.mcap", 2**63 + 5
    with open(shipped, "rb") as f, open(high, "wb") as out:
        reader, writer = make_reader(f), Writer(out)
        writer.start()
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        schemas, channels = {}, {}
        for schema, channel, m in reader.iter_messages(log_time_order=False):
            if channel.id not in channels:
                if schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            if channel.topic == "/ctdg/frames":
                image = CompressedImage.FromString(m.data)
                image.frame_id = str(int(image.frame_id) + shift)
                data = image.SerializeToString()
            else:
                t = ctdg_pb2.Transition.FromString(m.data)
                t.state_frames[:] = [i + shift for i in t.state_frames]
                t.next_frame_id += shift
                for o in t.counterfactuals:
                    o.next_frame_id += shift
                data = t.SerializeToString()
            writer.add_message(channels[channel.id], m.log_time, data, m.publish_time, m.sequence)
        writer.finish()
    outputs = []
    for data in (shipped, high):
        ctdg_infer.augment(model, data, tmp_path / "out.mcap", factor=2, backend="tract", threads=1)
        with open(tmp_path / "out.mcap", "rb") as f:
            generated = [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=False)
                         if c.topic.startswith("/ctdg/counterfactual")]
        ids = [int(CompressedImage.FromString(d).frame_id) for t, d in generated if t.endswith("frames")]
        outputs.append((ids, [CompressedImage.FromString(d).data for t, d in generated if t.endswith("frames")],
                        [ctdg_pb2.Transition.FromString(d).reward for t, d in generated if not t.endswith("frames")]))
    (low_ids, low_pngs, low_rewards), (high_ids, high_pngs, high_rewards) = outputs
    assert low_ids == [2**63 + k for k in range(200)]
    assert high_ids == [shift + 600 + 1 + k for k in range(200)]  # above the largest, 2^63 + 5 + 600
    assert (low_pngs, low_rewards) == (high_pngs, high_rewards)


@pytest.mark.parametrize("model, data, backend", [
    ("acrobot/s-ctdg.onnx", "acrobot/demo.mcap", "dense"),
    ("acrobot/wre-ctdg.onnx", "acrobot/demo.mcap", "ort-cpu"),
    ("acrobot/s-ctdg-image.onnx", "acrobot/demo-images.mcap", "tract"),
])
def test_augment_is_byte_identical_to_the_cli(tmp_path, model, data, backend):
    model, data = MODELS / model, MODELS / data
    factor, seed, batch = (2, 5, 64) if "image" in model.name else (3, 11, 1000)
    by_cli, by_module = tmp_path / "cli.mcap", tmp_path / "module.mcap"
    run_cli("augment", str(model), str(data), "-o", str(by_cli), "--factor", str(factor), "--seed", str(seed),
            "--batch", str(batch), "--backend", backend, "--threads", "1")
    report = ctdg_infer.augment(model, data, by_module, factor=factor, seed=seed, batch=batch, backend=backend, threads=1)
    assert by_module.read_bytes() == by_cli.read_bytes()
    assert report["counterfactuals"] == (factor - 1) * report["observed"] > 0
    # Two draws among Acrobot's two other actions repeat one half the time, and share its row.
    assert (report["model_rows"] < report["counterfactuals"]) == (factor > 2) and report["model_rows"] > 0
    assert report["backend"] == backend and report["output"] == str(by_module)
    assert report["backend_reason"].startswith(backend)


def cpu_kernel() -> str | None:
    """The widest dense kernels this CPU runs, from /proc/cpuinfo's flags as dense::Kernel::detect
    reads them: `avx512f` (only with AVX2 and FMA beside it), `avx2+fma`, or None (an ARM CPU
    lists `Features`, not `flags`: none)."""
    lines = pathlib.Path("/proc/cpuinfo").read_text().splitlines()
    flags = set(next((line.split(":", 1)[1].split() for line in lines if line.startswith("flags")), []))
    if {"avx2", "fma"} <= flags:
        return "avx512f" if "avx512f" in flags else "avx2+fma"
    return None


def test_auto_leaves_small_batches_to_onnx_runtime(tmp_path):
    """`auto` takes the dense engine for the S-CTDG's batches where the CPU has its kernels and
    the batches are large enough, else ONNX Runtime's CPU provider, saying why
    (backend::dense_from_rows: from 2048 rows with AVX-512, 4096 with AVX2; without either,
    never). The branch expected is read from the CPU's flags, so that every machine checks one."""
    model, data = MODELS / "acrobot/s-ctdg.onnx", MODELS / "acrobot/demo.mcap"
    kernel = cpu_kernel()
    from_rows = {"avx512f": 2048, "avx2+fma": 4096}.get(kernel)
    # The rows augment expects of the whole run: factor 4 draws 3 of Acrobot's 2 other actions
    # per transition, and repeated draws share a row: 2000 * 2 * (1 - 1/2^3).
    run_rows = 3500
    for batch in (4096, 2048, 2047, 512):
        report = ctdg_infer.augment(model, data, tmp_path / f"batch-{batch}.mcap", batch=batch)
        rows, why = min(batch, run_rows), report["backend_reason"]
        if kernel is None:
            expected = "ort-cpu", re.escape("dense passed over for batches: this CPU has neither AVX2 + FMA nor AVX-512")
        elif rows < from_rows:
            expected = "ort-cpu", re.escape(f"dense passed over: batches of {rows} rows, under the {from_rows} from "
                                            f"which it outruns ONNX Runtime with {kernel}")
        else:
            expected = "dense", (rf"^dense \(CPU, batched, \d+ thread\(s\), {re.escape(kernel)} kernels\): products "
                                 r"\d+ columns wide on average, at least 256")
        assert report["backend"] == expected[0] and re.search(expected[1], why), (batch, why)


def test_augment_with_an_opened_model_is_the_same_file_and_keeps_it_open(tmp_path):
    """A Counterfactual shared by several calls (a worker's model loaded once) writes what the
    path opened per call writes; asking it for another engine is refused."""
    model = ctdg_infer.Counterfactual(ACROBOT, backend="tract", threads=1)
    by_path = tmp_path / "path.mcap"
    ctdg_infer.augment(ACROBOT, DEMO, by_path, factor=3, seed=4, backend="tract", threads=1)
    for i in range(2):
        out = tmp_path / f"opened-{i}.mcap"
        report = ctdg_infer.augment(model, DEMO, out, factor=3, seed=4)
        assert out.read_bytes() == by_path.read_bytes() and report["backend"] == "tract"
    with pytest.raises(ValueError, match="the model is opened already, on tract"):
        ctdg_infer.augment(model, DEMO, tmp_path / "x.mcap", backend="ort-cpu")
    assert not (tmp_path / "x.mcap").exists()


def test_augment_releases_the_gil(tmp_path):
    """While a thread augments a file, the main thread runs Python. The call writes its output
    as `.out.mcap.PID.partial` and renames it before it returns, so a loop turn of the main
    thread that finds the partial file before and after it ran while the call was in flight; a
    call holding the GIL from the file's creation to its rename would leave no such turn. No
    clock is read and no spans compared: the machine's load changes how many turns fit, not
    what a turn shows."""
    # The image U-Net at factor 2: a model row per transition, a second or more of work.
    model, data = MODELS / "acrobot/s-ctdg-image.onnx", MODELS / "acrobot/demo-images.mcap"
    out = tmp_path / "out.mcap"
    reports = []
    worker = threading.Thread(target=lambda: reports.append(
        ctdg_infer.augment(model, data, out, factor=2, backend="tract", threads=1)))
    in_flight = lambda: any(tmp_path.glob(".out.mcap.*.partial"))
    turns = 0
    worker.start()
    while worker.is_alive():
        if in_flight():
            done = sum(1 for _ in range(100))
            if in_flight():
                turns += done
    worker.join()
    assert turns > 0, "no Python ran on the main thread while augment was writing its file"
    assert reports and reports[0]["observed"] > 0 and sorted(tmp_path.iterdir()) == [out]


def test_calls_past_a_batch_run_in_batches_in_order():
    """generate and act_batch run B rows past augment's largest batch (65 536) a batch at a time,
    so the engines' buffers stay those of one batch: each row's outcome is its own, in order, and
    a non-finite state is named by its index in the call."""
    rows = 65_536 + 3
    model = ctdg_infer.Counterfactual(ACROBOT, backend="dense", threads=1)
    inputs = random_inputs(model, rows, seed=3)
    whole = model.generate(**inputs)
    for part in (slice(0, 3), slice(rows - 3, rows)):
        alone = model.generate(**{k: v[part] for k, v in inputs.items()})
        np.testing.assert_allclose(whole.cf_next_state[part], alone.cf_next_state, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(whole.cf_reward[part], alone.cf_reward, rtol=1e-5, atol=1e-6)
    policy = ctdg_infer.Policy(MODELS / "acrobot/cql.onnx", backend="dense")
    states = np.random.default_rng(4).normal(size=(rows, *policy.state_shape)).astype(np.float32)
    actions = policy.act_batch(states)
    assert actions.shape == (rows,)
    np.testing.assert_array_equal(actions[-3:], policy.act_batch(states[-3:]))
    # Indices in the call, not in its batch of 65 536: of an input, and of an output.
    huge = states.copy()
    huge[rows - 2] = 3e38  # finite, past float32 once scaled
    with pytest.raises(ctdg_infer.Error, match=f"the policy's output `q_values` for state {rows - 2} of the call is"):
        policy.act_batch(huge)
    states[rows - 2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=f"^state {rows - 2} of the call holds the non-finite value NaN$"):
        policy.act_batch(states)


def test_act_waits_for_another_threads_batch_without_the_gil():
    """`act` called while another thread's `act_batch` runs the policy (without the GIL) waits
    for it without the GIL, so that Python's other threads run meanwhile. With the GIL's forced
    switches turned off (a switch interval of 1000 s), a thread gives the GIL away only where it
    blocks: the main thread finds `inside` set only if an `act` let the GIL go inside (one holding
    the GIL while it waits leaves no such turn, whatever the machine's speed). No clock is read;
    the sleeps only yield the GIL."""
    policy = ctdg_infer.Policy(MODELS / "acrobot/cql.onnx", backend="dense")
    states = np.random.default_rng(5).normal(size=(16_384, *policy.state_shape)).astype(np.float32)
    expected = policy.act(states[0])
    done, inside, seen, actions = threading.Event(), [False], [], []

    def batches():
        while not done.is_set():
            policy.act_batch(states)

    def acts():
        try:
            for _ in range(100):
                inside[0] = True
                actions.append(policy.act(states[0]))
                inside[0] = False
                if seen:
                    break
                time.sleep(0.001)
        finally:
            done.set()

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1000)
    try:
        workers = [threading.Thread(target=batches), threading.Thread(target=acts)]
        for worker in workers:
            worker.start()
        while not done.is_set():
            if inside[0]:
                seen.append(True)
            done.wait(0.001)
        for worker in workers:
            worker.join()
    finally:
        sys.setswitchinterval(interval)
    assert seen, "no Python ran while an act waited for the policy"
    assert actions and set(actions) == {expected}


def test_the_wheel_of_this_interpreter_is_tried_first_and_the_search_after_it(tmp_path):
    """Without ORT_DYLIB_PATH, ONNX Runtime comes from the onnxruntime wheel this interpreter
    would import, tried first: should its library not load, the command line's search follows
    ($VIRTUAL_ENV's wheel, here the real one), and an error cites each library by where it came
    from. Each in a fresh process, as a process loads one library. `ort_lib=` is cited as such."""
    fake = tmp_path / "site/onnxruntime"
    (fake / "capi").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "capi/libonnxruntime.so.9.9.9").write_bytes(b"not a library")
    probe = ("import ctdg_infer, sys\n"
             "try:\n    print(ctdg_infer.Counterfactual(sys.argv[1], backend='ort-cpu').backend_reason)\n"
             "except ctdg_infer.Error as e:\n    print('refused:', e)")
    env = {k: v for k, v in os.environ.items() if k != "ORT_DYLIB_PATH"} | {"PYTHONPATH": str(fake.parent)}

    def opened(**changes) -> str:
        run = subprocess.run([sys.executable, "-c", probe, str(ACROBOT)], env=env | changes, capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        return run.stdout

    wheel = pathlib.Path(ort.__file__).parent / "capi"
    reason = opened(VIRTUAL_ENV=sys.prefix)
    assert reason.startswith("ort-cpu: ONNX Runtime") and str(wheel) in reason, reason
    # No other wheel to be found (no venv, no python3 on PATH): the error names both tried.
    refused = opened(VIRTUAL_ENV=str(tmp_path), PATH=str(tmp_path))
    if not refused.startswith("refused:"):
        pytest.skip(f"this machine has a system ONNX Runtime: {refused}")
    assert f"{fake}/capi/libonnxruntime.so.9.9.9 (the onnxruntime wheel of this interpreter)" in refused, refused
    assert "libonnxruntime.so (the system library path)" in refused, refused
    with pytest.raises(ctdg_infer.Error, match=re.escape("/nonexistent/libonnxruntime.so (ort_lib=)")):
        ctdg_infer.Counterfactual(ACROBOT, backend="ort-cpu", ort_lib="/nonexistent/libonnxruntime.so")


@pytest.mark.parametrize("backend", [None, "tract", "dense", "ort-cpu"])
@pytest.mark.parametrize("name", POLICIES)
def test_policy_acts_as_onnxruntime(name, backend):
    policy = ctdg_infer.Policy(MODELS / name, backend=backend)
    states = np.random.default_rng(0).normal(size=(300, *policy.state_shape)).astype(np.float32)
    s = session(MODELS / name)
    batch = policy.act_batch(states)
    singles = [policy.act(state) for state in states]
    if policy.metadata["ctdg.action_space"].startswith("discrete"):
        q, action = s.run(["q_values", "action"], {"state": states})
        assert batch.dtype == np.int64 and batch.shape == (300,)
        assert all(isinstance(a, int) for a in singles)
        # Where float rounding could break a tie, any of the best actions is right.
        best = q >= q.max(axis=1, keepdims=True) - 1e-5
        assert best[np.arange(300), batch].all() and best[np.arange(300), singles].all()
        assert (batch == action).mean() > 0.99
    else:
        (action,) = s.run(["action"], {"state": states})
        np.testing.assert_allclose(batch, action, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.stack(singles), action, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"state: expected shape \[%d, %d\], got \[1, %d, %d\]" % (
            *policy.state_shape, *policy.state_shape)):
        policy.act(states[:1])
    # tract's tanh returns a finite value for NaN: no engine is given one.
    states[3, 0, 0] = np.nan
    # A bad argument, as a model's non-finite input is.
    with pytest.raises(ValueError, match="state 3 of the call holds the non-finite value NaN"):
        policy.act_batch(states)
    with pytest.raises(ValueError, match="state 0 of the call holds the non-finite value NaN"):
        policy.act(states[3])


@pytest.mark.parametrize("name, flags", [
    ("acrobot/cql.onnx", ["--episodes", "40", "--parallel", "16", "--seed", "3"]),
    ("diabetes/d3qn.onnx", ["--episodes", "200", "--seed", "1", "--noise", "none"]),
])
def test_eval_matches_the_cli(name, flags):
    kwargs = {flag.removeprefix("--"): int(value) if value.isdigit() else value
              for flag, value in zip(flags[::2], flags[1::2])}
    got = ctdg_infer.eval(MODELS / name, **kwargs)
    expected = json.loads(run_cli("eval", str(MODELS / name), *flags, "--json"))
    timing = {"seconds", "steps_per_second"}
    assert {k: v for k, v in got.items() if k not in timing} == {k: v for k, v in expected.items() if k not in timing}


def test_offline_eval_matches_the_cli():
    got = ctdg_infer.eval(MODELS / "acrobot/cql.onnx", DEMO)
    assert got == json.loads(run_cli("eval", str(MODELS / "acrobot/cql.onnx"), str(DEMO), "--json"))
    assert got["transitions"] == 2000
    # The rollouts' options do not apply offline: refused, as the command line's flags are.
    with pytest.raises(ValueError, match=r"episodes, seed given with data=.*demo.mcap: an offline evaluation"):
        ctdg_infer.eval(MODELS / "acrobot/cql.onnx", DEMO, episodes=10, seed=3)


def test_offline_eval_is_the_policys_agreement_and_q_values_on_the_logged_transitions(tmp_path):
    """The offline report computed here from its definitions (src/eval.rs, `offline`), by
    python_train's reader and onnxruntime-python: on every observed transition, the share where
    the Q-values' argmax is the logged action, the means of the largest Q-value and of the
    logged action's, and the frequencies of the policy's and of the logged actions. The
    counterfactuals of an augmented file are not evaluated on: its report is its source's."""
    from ctdg_train.dataset import read_dataset

    policy = MODELS / "acrobot/cql.onnx"
    augmented = tmp_path / "augmented.mcap"
    ctdg_infer.augment(ACROBOT, DEMO, augmented, factor=3, seed=2)
    for data in (DEMO, augmented):
        ds = read_dataset(data)
        q, action = session(policy).run(["q_values", "action"], {"state": ds.state})
        chosen, logged, n = q.argmax(axis=1), ds.discrete_action, len(ds)
        np.testing.assert_array_equal(chosen, action)
        got = ctdg_infer.eval(policy, data)
        assert got["transitions"] == n and got["policy_action_std"] == [], got
        assert got["agreement"] == pytest.approx(np.mean(chosen == logged), abs=1e-9)
        assert got["mean_max_q"] == pytest.approx(q.max(axis=1).astype(np.float64).mean(), rel=1e-5)
        assert got["mean_logged_q"] == pytest.approx(q[np.arange(n), logged].astype(np.float64).mean(), rel=1e-5)
        assert got["policy_action_mean"] == pytest.approx(np.bincount(chosen, minlength=3) / n, abs=1e-9)
        assert got["logged_action_mean"] == pytest.approx(np.bincount(logged, minlength=3) / n, abs=1e-9)
    assert len(read_dataset(augmented).generated.state) == 2 * 2000


def normal_noise(spec: str) -> tuple[str, str, float, float]:
    """`KIND:normal:MEAN:STD` with its numbers read: `1` and `1.0` are the same noise."""
    kind, law, mean, std = spec.split(":")
    return kind, law, float(mean), float(std)


def test_rollouts_add_the_observation_noise_and_agree_with_gymnasium():
    """`eval` observes the environment as the policy's training data did: the metadata's noise
    added to each frame (the same episodes without it give other returns), and the frames
    stacked as python_train stacks them. Gymnasium's Acrobot-v1 with python_train's noise and
    stack (evaluate.returns, offline.episode_returns) is the reference; the two draw their
    episodes and noise from different RNGs, so only their mean returns can agree, within 4
    standard errors of the difference of the means."""
    from ctdg_train.evaluate import returns

    model = MODELS / "acrobot/cql.onnx"
    metadata_noise = ctdg_infer.Policy(model).metadata["ctdg.noise"]
    noisy = ctdg_infer.eval(model, episodes=10_000, seed=1)
    clean = ctdg_infer.eval(model, episodes=10_000, seed=1, noise="none")
    assert normal_noise(noisy["noise"]) == normal_noise(metadata_noise) and clean["noise"] == "none"
    assert (noisy["mean"], noisy["std"]) != (clean["mean"], clean["std"])
    # At these sizes the bound is about 3.5 in return: leaving the noise out moves the mean by
    # about 7 and is seen, a smaller change may not be.
    reference = returns(str(model), episodes=1_500)
    bound = 4 * np.sqrt(noisy["std"] ** 2 / noisy["episodes"] + reference.var(ddof=1) / len(reference))
    assert abs(noisy["mean"] - reference.mean()) < bound, (noisy["mean"], reference.mean(), bound)


def stub_parameters(node: ast.FunctionDef) -> list[tuple]:
    """(name, kind, default) of each parameter a stub declares, `self` left out."""
    a, empty, P = node.args, inspect.Parameter.empty, inspect.Parameter
    positional = [(p, P.POSITIONAL_ONLY) for p in a.posonlyargs] + [(p, P.POSITIONAL_OR_KEYWORD) for p in a.args]
    defaults = [empty] * (len(positional) - len(a.defaults)) + [ast.literal_eval(d) for d in a.defaults]
    params = [(p.arg, kind, d) for (p, kind), d in zip(positional, defaults)]
    params += [(a.vararg.arg, P.VAR_POSITIONAL, empty)] if a.vararg else []
    params += [(p.arg, P.KEYWORD_ONLY, empty if d is None else ast.literal_eval(d)) for p, d in zip(a.kwonlyargs, a.kw_defaults)]
    params += [(a.kwarg.arg, P.VAR_KEYWORD, empty)] if a.kwarg else []
    return [p for p in params if p[0] != "self"]


def module_parameters(obj) -> list[tuple]:
    """The same of a callable of the module, from the signature pyo3 gives it."""
    return [(p.name, p.kind, p.default) for p in inspect.signature(obj).parameters.values() if p.name != "self"]


def words(text: str | None) -> str:
    """A docstring's words: the stubs' lines are wrapped at other places than the Rust's."""
    return " ".join((text or "").split())


def test_the_stubs_describe_the_module():
    """The installed package carries its stubs and the py.typed marker, and they name exactly
    what the module has, down to the methods and properties of each class, with its parameters
    (names, kinds, defaults) and its docstrings, word for word: help() shows the stubs' text."""
    package = pathlib.Path(ctdg_infer.__file__).parent
    assert (package / "py.typed").exists()
    stub = ast.parse((package / "__init__.pyi").read_text())
    assert words(ctdg_infer.__doc__) == words(ast.get_docstring(stub))
    public = lambda names: {n for n in names if not n.startswith("_")}
    declared = {node.name: node for node in stub.body if isinstance(node, (ast.ClassDef, ast.FunctionDef))}
    # The extension module itself is an attribute of the package maturin makes around it.
    assert set(declared) == public(n for n in dir(ctdg_infer) if not isinstance(getattr(ctdg_infer, n), types.ModuleType))
    checked = 0
    for name, node in declared.items():
        item = getattr(ctdg_infer, name)
        assert item.__doc__, f"{name} has no docstring"
        assert words(item.__doc__) == words(ast.get_docstring(node)), name
        if isinstance(node, ast.FunctionDef):
            assert module_parameters(item) == stub_parameters(node), name
            checked += 1
        elif name != "Error":
            members = {m.name: m for m in node.body if isinstance(m, ast.FunctionDef)}
            assert public(members) == public(dir(item)), name
            for member, m in members.items():
                if member == "__init__":
                    assert module_parameters(item) == stub_parameters(m), name
                elif not member.startswith("_"):
                    assert words(getattr(item, member).__doc__) == words(ast.get_docstring(m)), f"{name}.{member}"
                    if not any(isinstance(d, ast.Name) and d.id == "property" for d in m.decorator_list):
                        assert module_parameters(getattr(item, member)) == stub_parameters(m), f"{name}.{member}"
                checked += 1
    assert checked > len(declared)  # the walk reached the classes' members


def test_a_long_call_stops_on_ctrl_c_and_writes_nothing(tmp_path):
    """The GIL is released for the whole run, so Python sees a signal only when the call
    returns: the module checks for one every 50 ms, stops the run at its next batch and raises
    KeyboardInterrupt, leaving no output. Each call here would run for a minute or more."""
    import signal

    # Ctrl-C as Python handles it by default, whatever handler the libraries of earlier tests
    # left in this process.
    found = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        calls = {
            "eval": lambda: ctdg_infer.eval(MODELS / "acrobot/cql.onnx", episodes=5_000_000),
            "augment": lambda: ctdg_infer.augment(MODELS / "acrobot/s-ctdg-image.onnx", MODELS / "acrobot/demo-images.mcap",
                                                  tmp_path / "out.mcap", factor=40, batch=1, backend="tract", threads=1),
        }
        for name, call in calls.items():
            started, sent = time.monotonic(), []

            def ctrl_c():
                sent.append(round(time.monotonic() - started, 3))
                os.kill(os.getpid(), signal.SIGINT)

            threading.Timer(0.3, ctrl_c).start()
            try:
                call()
            except KeyboardInterrupt:
                pass
            else:  # the call, and when its signal went
                pytest.fail(f"{name} ran to its end in {time.monotonic() - started:.1f} s; SIGINT sent at {sent} s, "
                            f"the SIGINT handler found {found!r}")
    finally:
        signal.signal(signal.SIGINT, found)
    assert list(tmp_path.iterdir()) == []
