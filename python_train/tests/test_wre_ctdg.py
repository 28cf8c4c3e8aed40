"""WRe-CTDG: the adversarial training moves the right way, Algorithm 1 exports as one graph with
the contract's counterfactual interface, and the Rust `ctdg-infer augment` runs it unchanged."""

import csv
import json
import subprocess

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train.__main__ import main as cli
from ctdg_train.dataset import read_dataset
from ctdg_train.export import model_id
from ctdg_train.s_ctdg import counterfactual_pairs
from ctdg_train.wre_ctdg import WReCTDG, load_checkpoint
from test_interop import ctdg_infer

INPUTS = ["state", "next_state", "action", "cf_action"]
OUTPUTS = ["cf_next_state", "cf_reward", "noise"]
SHORT = ["--iterations", "200", "--eval-every", "50"]


@pytest.fixture(scope="module")
def acrobot(tmp_path_factory, dataset_path):
    run = tmp_path_factory.mktemp("wre-acrobot")
    cli(["wre-ctdg", "--data", str(dataset_path), "--out", str(run), "--val-fraction", "0.3", *SHORT])
    cli(["export", "--run", str(run), "--out", str(run / "wre.onnx"), "--golden", str(run / "golden.json")])
    return run


@pytest.fixture(scope="module")
def diabetes(tmp_path_factory, diabetes_path):
    """Diabetes' reward varies (1/Y at the end, 0 before); Acrobot's is -1 at every step."""
    run = tmp_path_factory.mktemp("wre-diabetes")
    cli(["wre-ctdg", "--data", str(diabetes_path), "--out", str(run), *SHORT])
    return run


def log(run):
    return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(open(run / "log.csv"))]


def test_training_moves_the_right_way(acrobot, diabetes):
    rows = log(acrobot)
    assert [int(r["iteration"]) for r in rows] == [50, 100, 150, 200]
    # The critic's loss W + lambda_G GP falls as it learns to tell encoded tuples from generated
    # ones, and -W, its Wasserstein estimate, leaves the 0 of an untrained critic upwards.
    assert rows[-1]["critic_loss"] < 0.5 * rows[0]["critic_loss"]
    assert max(-r["w"] for r in rows) > 0.1
    # Abduction then prediction under the factual action gives back the observed frame.
    assert rows[-1]["consistency_mse"] < 0.01
    _, ckpt = load_checkpoint(acrobot)
    assert ckpt["val"]["iteration"] == 200  # the latest model, not one chosen on ground truth
    assert ckpt["val"]["mae_state"] == pytest.approx(rows[-1]["val_mae_state"], rel=1e-5)
    # E_u's reward (the Eq. 4.8 term) improves, in training and on held-back observed transitions.
    rows = log(diabetes)
    assert rows[-1]["reward_mse"] < 0.5 * rows[0]["reward_mse"]
    assert rows[-1]["val_factual_mae_reward"] < rows[0]["val_factual_mae_reward"]


def test_graph_interface_and_metadata(acrobot):
    model = onnx.load(acrobot / "wre.onnx")
    onnx.checker.check_model(model, full_check=True)
    shapes = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in [*model.graph.input, *model.graph.output]}
    assert shapes == {"state": ["batch", 2, 6], "next_state": ["batch", 6], "action": ["batch", 3],
                      "cf_action": ["batch", 3], "cf_next_state": ["batch", 6], "cf_reward": ["batch", 1],
                      "noise": ["batch", 6]}
    assert [v.name for v in model.graph.input] == INPUTS
    props = {p.key: p.value for p in model.metadata_props}
    torch_model, ckpt = load_checkpoint(acrobot)
    assert props["ctdg.framework"] == "wre-ctdg" and props["ctdg.kind"] == "counterfactual"
    assert props["ctdg.model_id"] == model_id(torch_model)
    assert float(props["ctdg.val_mae_state"]) == ckpt["val"]["mae_state"]
    assert (props["ctdg.env"], props["ctdg.stack_len"], props["ctdg.action_space"]) == ("Acrobot-v1", "2", "discrete:3")


def test_only_s_ctdg_runs_make_an_ensemble(acrobot, run_dir, tmp_path):
    out = tmp_path / "mixed.onnx"
    with pytest.raises(ValueError, match=r"only S-CTDG runs export as an ensemble; the runs hold \['s-ctdg', 'wre-ctdg'\]"):
        cli(["export", "--run", str(run_dir), str(acrobot), "--out", str(out)])
    assert not out.exists()


def test_onnx_is_algorithm_1(acrobot, read, dataset_path):
    """onnxruntime on real rows equals the torch steps of Algorithm 1 done one by one."""
    pairs = counterfactual_pairs(read(dataset_path))
    rows = np.random.default_rng(0).choice(len(pairs["state"]), size=97, replace=False)
    inputs = {k: pairs[k][rows] for k in INPUTS}
    got = dict(zip(OUTPUTS, ort.InferenceSession(str(acrobot / "wre.onnx")).run(OUTPUTS, inputs)))
    m, _ = load_checkpoint(acrobot)
    s, s1, a, a_cf = (torch.from_numpy(inputs[k]) for k in INPUTS)
    with torch.no_grad():
        u, _ = m.encode(m.z_next(s1), s, a)                     # abduction
        z_cf = m.generate(u, s, a_cf)                           # prediction under a'
        _, head = m.encode(z_cf, s, a_cf)                       # reward of the new tuple
    np.testing.assert_allclose(got["noise"], u.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(got["cf_next_state"], (m.next_mean + m.next_std * z_cf).numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(got["cf_reward"], (m.reward_mean + m.reward_std * head).numpy(), atol=1e-4, rtol=0)
    golden = json.loads((acrobot / "golden.json").read_text())
    assert set(golden["outputs"]) == set(OUTPUTS)


def test_rust_augments_with_it(acrobot, read, dataset_path, tmp_path):
    """`ctdg-infer augment` runs the WRe-CTDG graph as it is, and writes what onnxruntime computes."""
    out = tmp_path / "augmented.mcap"
    run = subprocess.run([str(ctdg_infer()), "augment", str(acrobot / "wre.onnx"), str(dataset_path), "-o",
                          str(out), "--backend", "tract"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    gen, ds = read_dataset(out).generated, read(dataset_path)
    assert len(gen) > 0
    src = gen.source_index.astype(np.int64)
    inputs = {"state": ds.state[src], "next_state": ds.next_frame[src], "action": ds.action[src],
              "cf_action": gen.action}
    cf_next_state, cf_reward = ort.InferenceSession(str(acrobot / "wre.onnx")).run(OUTPUTS[:2], inputs)
    np.testing.assert_allclose(gen.next_frame, cf_next_state, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(gen.reward, cf_reward[:, 0], rtol=1e-4, atol=1e-4)


def test_observations_alone_train_and_score_the_factual_reconstruction(dataset_path, tmp_path):
    """A dataset without ground truth (a Minari import, a real log) trains: validation scores
    abduction then prediction under a_t itself, where copying the factual outcome is exact."""
    data = tmp_path / "observed.mcap"
    cli(["subset", "--data", str(dataset_path), "--out", str(data), "--transitions", "1200",
         "--ground-truth-share", "0"])
    cli(["wre-ctdg", "--data", str(data), "--out", str(tmp_path / "run"), "--val-fraction", "0.3",
         "--iterations", "20", "--eval-every", "10"])
    val = load_checkpoint(tmp_path / "run")[1]["val"]
    assert val["copy_mae_state"] == 0 and val["copy_mae_reward"] == 0 and val["mae_state"] > 0


@pytest.mark.parametrize("noise_dim", [None, 4])
def test_skips_are_a_fixed_identity_where_the_dimensions_match_and_learnt_where_not(dataset_path, tmp_path,
                                                                                      noise_dim):
    """U = D (Acrobot's 6, the default): both skips stay the identity; U = 4: they train with E_u
    and G_s, a little in two steps."""
    flags = [] if noise_dim is None else ["--noise-dim", str(noise_dim)]
    cli(["wre-ctdg", "--data", str(dataset_path), "--out", str(tmp_path), "--val-fraction", "0.3",
         "--iterations", "2", "--eval-every", "2", "--critic-steps", "1", *flags])
    model, ckpt = load_checkpoint(tmp_path)
    torch.manual_seed(0)  # the run's seed: the initialisation it started from
    start = WReCTDG(**ckpt["config"])
    for name in ("encoder_skip", "generator_skip"):
        trained, initial = getattr(model, name).weight, getattr(start, name).weight
        if noise_dim is None:
            assert torch.equal(trained, torch.eye(6)) and not trained.requires_grad
        else:
            assert trained.shape in {(4, 6), (6, 4)} and trained.requires_grad
            assert 0 < (trained - initial).abs().max() < 1e-2, name
