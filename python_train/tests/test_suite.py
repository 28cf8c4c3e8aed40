"""`python -m ctdg_train suite` at a tiny budget: every stage runs, the results, models and report
come out, a second run does nothing, and a changed flag redoes exactly the stages it reaches."""

import hashlib
import json
import os
import sys

import onnxruntime as ort
import pytest

from ctdg_train.__main__ import main as cli

ENVS = ["acrobot", "diabetes"]  # one discrete robotic env, one exact-noise study; the others' collectors have their own tests
TINY = ["--envs", *ENVS, "--transitions", "1100", "--test-transitions", "200", "--s-ctdg-iterations", "40",
        "--s-ctdg-eval-every", "20", "--wre-iterations", "20", "--wre-eval-every", "10", "--jobs", "2"]


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    root = tmp_path_factory.mktemp("suite")
    argv = ["suite", "--out", str(root / "runs"), "--models", str(root / "models"), "--report", str(root / "docs"), *TINY]
    cli(argv)
    return root, argv


def stamps(root):
    return {p.name: p.stat().st_mtime_ns for p in (root / "runs" / "stamps").iterdir()}


def test_every_stage_produces_its_outputs(suite):
    root, _ = suite
    results = json.loads((root / "runs" / "results.json").read_text())
    assert [(r["env"], r["framework"]) for r in results] == [(e, f) for e in ENVS for f in ("s-ctdg", "wre-ctdg")]
    for r in results:
        assert r["pairs"] > 0 and r["copy_mae_state"] > 0 and r["mae_state"] > 0
        assert r["iterations"] == (40 if r["framework"] == "s-ctdg" else 20)
        model = root / "models" / r["env"] / f"{r['framework']}.onnx"
        meta = ort.InferenceSession(str(model)).get_modelmeta().custom_metadata_map
        assert meta["ctdg.framework"] == r["framework"]
        golden = json.loads((root / "models" / r["env"] / f"{r['framework']}.golden.json").read_text())
        assert golden["model"] == model.name
    report = (root / "docs" / "RESULTS.md").read_text()
    assert report.count("| acrobot |") == 2 and report.count("| diabetes |") == 2
    for r in results:
        png = root / "docs" / "figures" / f"{r['env']}-{r['framework']}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"figures/{png.name}" in report


def test_second_run_is_a_no_op_and_a_flag_redoes_only_what_it_reaches(suite, capsys):
    root, argv = suite
    before = stamps(root)
    capsys.readouterr()
    cli(argv)
    out = capsys.readouterr().out
    assert "running" not in out and out.count("up to date") == len(before) == 2 * 2 + 2 * 2 * 3
    assert stamps(root) == before

    cli([a if a != "20" or argv[i - 1] != "--wre-iterations" else "30" for i, a in enumerate(argv)])
    after = stamps(root)
    redone = sorted(k for k in before if after[k] != before[k])
    assert redone == sorted(f"{e}-wre-ctdg-{s}.json" for e in ENVS for s in ("train", "export", "validate"))
    results = json.loads((root / "runs" / "results.json").read_text())
    assert {r["framework"]: r["iterations"] for r in results} == {"s-ctdg": 40, "wre-ctdg": 30}


def test_a_failed_stage_names_itself_and_leaves_no_stamp(tmp_path, capsys):
    """The stage's own error closes the message, which the command prints without a traceback."""
    from ctdg_train.__main__ import run

    (tmp_path / "acrobot" / "train.mcap").mkdir(parents=True)  # collect refuses to write a directory
    argv = ["suite", "--out", str(tmp_path), "--envs", "acrobot", "--transitions", "10", "--test-transitions", "10"]
    with pytest.raises(RuntimeError, match=r"(?s)stage acrobot-collect-train failed .*it is a directory"):
        cli(argv)
    assert not (tmp_path / "stamps" / "acrobot-collect-train.json").exists()
    capsys.readouterr()
    assert run(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: stage acrobot-collect-train failed") and "Traceback" not in err, err


def test_ant_gets_its_own_settings_unless_told_otherwise(tmp_path):
    from ctdg_train import suite

    def commands(**flags):
        args = suite.Args(out=str(tmp_path), **flags)
        return suite.dataset_stages(args, "ant", tmp_path)[0].argv, suite.train_stages(args, "ant", "s-ctdg", tmp_path)[0].argv

    collect, train = commands()
    assert collect[-2:] == ["--counterfactuals", "10"]
    assert train[train.index("--iterations") + 1] == "50000"
    assert train[-len(suite.S_CTDG_ENV_FLAGS["ant"]):] == suite.S_CTDG_ENV_FLAGS["ant"]
    _, tiny = commands(s_ctdg_iterations=40)  # a smaller budget stays smaller
    assert tiny[tiny.index("--iterations") + 1] == "40"
    collect, train = commands(env_flags=False)
    assert "--counterfactuals" not in collect and "--loss" not in train and "--state-inputs" not in train
    assert "--lr-schedule" not in train
    assert train[train.index("--iterations") + 1] == "100000"
    # Other environments keep the thesis' settings.
    args = suite.Args(out=str(tmp_path))
    assert "--loss" not in suite.train_stages(args, "halfcheetah", "s-ctdg", tmp_path)[0].argv


def test_ant_s_ctdg_is_an_ensemble_of_seeds_side_by_side(tmp_path):
    from ctdg_train import suite

    def stages(env, **flags):
        args = suite.Args(out=str(tmp_path), seed=5, **flags)
        return suite.train_stages(args, env, "s-ctdg", tmp_path) + suite.score_stages(args, env, "s-ctdg", tmp_path)

    ant = stages("ant")
    trains, (export, validate) = ant[:-2], ant[-2:]
    members = suite.S_CTDG_ENV_MEMBERS["ant"]
    assert members > 1
    runs = [tmp_path / "ant" / "s-ctdg"] + [tmp_path / "ant" / f"s-ctdg-{i}" for i in range(1, members)]
    assert [s.name for s in trains] == ["ant-s-ctdg-train"] + [f"ant-s-ctdg-train-{i}" for i in range(1, members)]
    for stage, run, seed in zip(trains, runs, [str(5 + i) for i in range(members)], strict=True):
        argv = stage.argv
        assert (argv[argv.index("--out") + 1], argv[argv.index("--seed") + 1]) == (str(run), seed)
        # the members differ in their seed and run directory only
        assert [a for a in argv if a not in (str(run), seed)] == [a for a in trains[0].argv if a not in (str(runs[0]), "5")]
    assert export.argv[:2 + members] == ["export", "--run", *map(str, runs)]
    assert export.inputs == [run / "s_ctdg.pt" for run in runs]
    assert validate.inputs[0] == runs[0] / "s-ctdg.onnx"
    assert len(stages("ant", env_flags=False)) == len(stages("halfcheetah")) == 3  # one run each


# Runner's rule, on stages of a few lines: a stage is redone when its inputs' or program's bytes
# change, whatever their mtimes say, and not when a file is rewritten with the same bytes.

COUNT = "import sys; open(sys.argv[1], 'a').write('x'); open(sys.argv[2], 'w').write('done')"


def counting(tmp_path, inputs):
    """A stage that appends to runs.txt, reading nothing: the test changes its inputs."""
    from ctdg_train.suite import Stage

    return Stage("count", ["-c", COUNT, str(tmp_path / "runs.txt"), str(tmp_path / "out.txt")],
                 inputs=inputs, outputs=[tmp_path / "out.txt"], program=sys.executable)


def ran(tmp_path, name="runs.txt"):
    return len((tmp_path / name).read_text()) if (tmp_path / name).exists() else 0


def runner(tmp_path):
    from ctdg_train.suite import Runner

    return Runner(tmp_path / "work", 1)


def test_an_input_with_new_bytes_is_stale_even_with_an_old_mtime(tmp_path, capsys):
    data = tmp_path / "in.txt"
    data.write_text("first")
    stage, r = counting(tmp_path, [data]), runner(tmp_path)
    r.run(stage)
    r.run(stage)
    assert ran(tmp_path) == 1 and "count: up to date" in capsys.readouterr().out
    stamp = json.loads(r.stamp(stage).read_text())
    assert stamp["inputs"] == {str(data): hashlib.sha256(b"first").hexdigest()}
    old = data.stat().st_mtime_ns
    data.write_text("other")  # same size
    os.utime(data, ns=(old, old))  # and the mtime it had, older than the stamp
    assert not r.fresh(stage)  # the same Runner: its cache of digests is not fooled either
    r.run(stage)
    assert ran(tmp_path) == 2 and "count: running" in capsys.readouterr().out


def test_an_input_rewritten_with_the_same_bytes_is_still_up_to_date(tmp_path):
    data = tmp_path / "in.txt"
    data.write_text("first")
    stage = counting(tmp_path, [data])
    runner(tmp_path).run(stage)
    data.write_text("first")
    later = runner(tmp_path).stamp(stage).stat().st_mtime_ns + 10**10
    os.utime(data, ns=(later, later))  # newer than the stamp: Make would redo it
    runner(tmp_path).run(stage)
    assert ran(tmp_path) == 1


def test_an_input_changed_while_the_stage_runs_leaves_it_stale(tmp_path):
    from ctdg_train.suite import Stage

    data = tmp_path / "in.txt"
    data.write_text("first")
    stage = Stage("grow", ["-c", COUNT, str(data), str(tmp_path / "out.txt")], inputs=[data],  # appends to data
                  outputs=[tmp_path / "out.txt"], program=sys.executable)
    r = runner(tmp_path)
    r.run(stage)
    assert data.read_text() == "firstx" and not r.fresh(stage)


def test_a_rebuilt_program_redoes_its_stage_and_nothing_downstream_of_a_same_output(tmp_path):
    from ctdg_train.suite import Stage

    tool, augmented = tmp_path / "tool", tmp_path / "augmented.txt"
    tool.write_text(f"#!/bin/sh\necho x >> {tmp_path / 'tool-runs.txt'}\necho same > {augmented}\n")
    tool.chmod(0o755)
    augment = Stage("augment", [], outputs=[augmented], program=str(tool))
    train = counting(tmp_path, [augmented])

    def resume():
        r = runner(tmp_path)
        r.run(augment)
        r.run(train)

    resume()
    assert (ran(tmp_path, "tool-runs.txt"), ran(tmp_path)) == (2, 1)  # "x\n" per run of the tool
    tool.write_text(tool.read_text())  # the same bytes, a new mtime
    resume()
    assert (ran(tmp_path, "tool-runs.txt"), ran(tmp_path)) == (2, 1)
    tool.write_text(tool.read_text() + "# rebuilt\n")
    resume()  # the tool reruns, and rewrites augmented.txt with the same bytes
    assert (ran(tmp_path, "tool-runs.txt"), ran(tmp_path)) == (4, 1)
    stamp = json.loads(runner(tmp_path).stamp(augment).read_text())
    assert stamp["program_sha256"] == hashlib.sha256(tool.read_bytes()).hexdigest()


def test_a_program_on_path_is_digested_where_path_finds_it(tmp_path, monkeypatch):
    from ctdg_train.suite import Stage

    bin_ = tmp_path / "bin"
    bin_.mkdir()
    tool = bin_ / "ctdg-tool"
    tool.write_text(f"#!/bin/sh\necho x >> {tmp_path / 'runs.txt'}\necho > {tmp_path / 'out.txt'}\n")
    tool.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_}{os.pathsep}{os.environ['PATH']}")
    stage = Stage("tool", [], outputs=[tmp_path / "out.txt"], program="ctdg-tool")
    runner(tmp_path).run(stage)
    assert runner(tmp_path).fresh(stage)
    tool.write_text(tool.read_text() + "# rebuilt\n")
    assert not runner(tmp_path).fresh(stage)
    runner(tmp_path).run(stage)
    assert ran(tmp_path) == 4


def test_a_stamp_without_digests_is_judged_by_mtime(tmp_path):
    data = tmp_path / "in.txt"
    data.write_text("first")
    stage = counting(tmp_path, [data])
    runner(tmp_path).run(stage)
    stamp = runner(tmp_path).stamp(stage)
    stamp.write_text(json.dumps({"argv": stage.argv, "seconds": 0.1, "program": stage.program}))  # the old format
    data.write_text("other")
    old = stamp.stat().st_mtime_ns - 10**9
    os.utime(data, ns=(old, old))
    runner(tmp_path).run(stage)
    assert ran(tmp_path) == 1  # not newer than the stamp: up to date, whatever its bytes
    # ...and stamped with the digests it has now, so that the next change of its bytes is seen.
    assert json.loads(stamp.read_text())["inputs"] == {str(data): hashlib.sha256(b"other").hexdigest()}
    data.write_text("third")
    os.utime(data, ns=(old, old))
    runner(tmp_path).run(stage)
    assert ran(tmp_path) == 2
    assert json.loads(stamp.read_text())["inputs"] == {str(data): hashlib.sha256(b"third").hexdigest()}


def test_a_missing_input_is_stale_and_the_stage_says_so_without_running(tmp_path):
    data = tmp_path / "in.txt"
    data.write_text("first")
    stage = counting(tmp_path, [data])
    runner(tmp_path).run(stage)
    data.unlink()
    assert not runner(tmp_path).fresh(stage)
    with pytest.raises(RuntimeError, match=r"stage count cannot start: .*in\.txt"):
        runner(tmp_path).run(stage)
    assert ran(tmp_path) == 1
