"""Both generators beyond Acrobot: S-CTDG and WRe-CTDG on HalfCheetah and Ant (box actions, K
counterfactual actions per transition) and Diabetes (discrete:2, N_S = 1) train, export with
onnxruntime parity, and validate, with box counterfactual actions entering the graph as their
values."""

import csv
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train.__main__ import main as cli
from ctdg_train import s_ctdg, wre_ctdg
from ctdg_train.s_ctdg import counterfactual_pairs
from ctdg_train.suite import S_CTDG_ENV_FLAGS
from ctdg_train.validate import score

INPUTS = ["state", "next_state", "action", "cf_action"]
# env: (box actions, action_space, N_S, D). MuJoCo episodes last up to 1 000 steps: 1 001
# transitions make two episodes, one for training and one for validation.
ENVS = {"halfcheetah": (True, "box:6:-1:1", 4, 17),
        "ant": (True, "box:8:-1:1", 4, 105),
        "diabetes": (False, "discrete:2", 1, 3)}


FRAMEWORKS = {"s-ctdg": ("train", s_ctdg.load_checkpoint, []),
              "wre-ctdg": ("wre-ctdg", wre_ctdg.load_checkpoint, ["--critic-steps", "1"])}


@pytest.fixture(scope="module")
def collected(tmp_path_factory, diabetes_path):
    """One small dataset per env, shared by both frameworks."""
    out = tmp_path_factory.mktemp("envs")

    def get(env):
        if env == "diabetes":
            return diabetes_path
        data = out / f"{env}.mcap"
        if not data.exists():
            cli(["collect", "--env", env, "--transitions", "1001", "--counterfactuals", "2", "--seed", "5",
                 "--out", str(data)])
        return data
    return get


@pytest.fixture(scope="module")
def run(request, tmp_path_factory, collected):
    env, framework = request.param
    out = tmp_path_factory.mktemp(f"{framework}-{env}")
    data = collected(env)
    command, _, extra = FRAMEWORKS[framework]
    if framework == "s-ctdg":  # as the suite trains it: Ant reads dims [0, 27) and fits absolute errors
        extra = [*extra, *S_CTDG_ENV_FLAGS.get(env, [])]
    cli([command, "--data", str(data), "--out", str(out), "--iterations", "20", "--eval-every", "10",
         "--val-fraction", "0.05", *extra])
    cli(["export", "--run", str(out), "--out", str(out / "model.onnx"), "--golden", str(out / "golden.json")])
    return env, framework, data, out


@pytest.mark.parametrize("run", [(e, f) for f in FRAMEWORKS for e in ENVS], indirect=True,
                         ids=lambda p: "-".join(p))
def test_train_export_validate(run, read):
    env, framework, data, out = run
    box, action_space, stack_len, state_dim = ENVS[env]
    ds = read(data)
    assert (ds.metadata["action_space"], ds.stack_len, ds.state_dim) == (action_space, stack_len, state_dim)
    a = int(action_space.split(":")[1])

    model = onnx.load(out / "model.onnx")
    props = {p.key: p.value for p in model.metadata_props}
    assert (props["ctdg.framework"], props["ctdg.action_space"], props["ctdg.stack_len"]) == \
        (framework, action_space, str(stack_len))
    shapes = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim] for v in model.graph.input}
    assert shapes == {"state": ["batch", stack_len, state_dim], "next_state": ["batch", state_dim],
                      "action": ["batch", a], "cf_action": ["batch", a]}

    golden = json.loads((out / "golden.json").read_text())
    inputs = {k: np.array(v["data"], np.float32).reshape(v["shape"]) for k, v in golden["inputs"].items()}
    if box:  # the box values themselves, within the box, not one-hot rows
        assert np.all(np.abs(inputs["cf_action"]) <= 1) and not np.isin(inputs["cf_action"], [0, 1]).all()
    else:
        assert set(inputs["cf_action"].sum(1)) == {1.0}
    got = ort.InferenceSession(str(out / "model.onnx")).run(["cf_next_state", "cf_reward"], inputs)
    for g, k in zip(got, ["cf_next_state", "cf_reward"]):
        np.testing.assert_allclose(g.ravel(), golden["outputs"][k]["data"], atol=1e-4, rtol=0)

    # validate runs the graph on every ground-truth pair and agrees with torch
    m = score(str(out / "model.onnx"), str(data))
    pairs = counterfactual_pairs(ds)
    if box:
        assert m["pairs"] == 2 * len(ds)
        np.testing.assert_array_equal(pairs["cf_action"], ds.cf_action)
    torch_model, ckpt = FRAMEWORKS[framework][1](out)
    if framework == "s-ctdg":
        assert ckpt["config"]["state_inputs"] == ([0, 27] if env == "ant" else [0, state_dim])
        assert ckpt["args"]["loss"] == ("l1" if env == "ant" else "mse")
        # Ant's lr is annealed to 0 over the run, the others' stays the thesis' 1e-4.
        last = list(csv.DictReader(open(out / "log.csv")))[-1]
        assert float(last["lr"]) == pytest.approx(0.0 if env == "ant" else 1e-4, abs=1e-12)
    with torch.no_grad():
        s, r = torch_model(*(torch.from_numpy(pairs[k]) for k in INPUTS))[:2]  # WRe-CTDG: and u
    assert m["mae_state"] == pytest.approx(np.abs(s.numpy() - pairs["cf_next_state"]).mean(), rel=1e-4)
    assert m["mae_reward"] == pytest.approx(np.abs(r.numpy() - pairs["cf_reward"]).mean(), rel=1e-4, abs=1e-6)
