"""`python -m ctdg_train study`: the report builder on a made-up results folder, and `--quick`
end to end (collect, subset, S-CTDG, ctdg-infer augment, D3QN and CQL on both arms), resumed."""

import json

import numpy as np
import onnxruntime as ort
import pytest

from ctdg_train.__main__ import main as cli
from ctdg_train.offline import EvalLog
from ctdg_train import d3qn
from ctdg_train.diabetes import DiabetesEnv
from ctdg_train.collect import ENVS
from ctdg_train.study import (ARMS, ROWS, Args, action_kind, budgets, command_line, data_stages, diabetes_figures,
                              generator_iterations, generator_stages, learners, policy_stages, row_arms, seeds,
                              settle)
from ctdg_train.study_report import DISCUSSION, NOTE, fmt, spread, trend_figure, write_report
from ctdg_train.stats import difference
from conftest import ctdg_infer

FINALS = {"none": [-500.0, -490.0, -495.0], "s-ctdg": [-200.0, -210.0, -190.0], "oracle": [-520.0, -480.0, -470.0]}


def fake_results(root):
    """Three seeds per arm of one Acrobot D3QN table; each run's log has two evaluations, the
    last with mean FINALS[arm][seed] and best episode 10 above it."""
    runs = []
    for arm, finals in FINALS.items():
        for seed, final in enumerate(finals):
            run = root / arm / f"seed-{seed}"
            run.mkdir(parents=True)
            log = EvalLog(run)
            for step, mean in ((500, final - 50), (1000, final)):
                log.write(step=step, loss=1.0, q_mean=0.0, eval_return_mean=mean, eval_return_std=5.0,
                          eval_return_min=mean - 10, eval_return_max=mean + 10, seconds=1.0)
            log.close("fake")
            runs.append({"row": "acrobot", "env": "Acrobot-v1", "arm": arm, "learner": "d3qn", "budget": 1,
                         "steps": 1000, "seed": seed, "log": str(run / "log.csv"), "best": final + 10,
                         "best_mean": final, "final": final, "final_std": 5.0})
    data = [{"row": "acrobot", "arm": a, "observed": 100, "generated": g, "observed_terminated": 0,
             "generated_terminated": t} for a, g, t in (("none", 0, 0), ("s-ctdg", 300, 4), ("oracle", 200, 9))]
    return {"command": "python -m ctdg_train study --seeds 3", "settings": {"seeds": 3, "subset": 100},
            "machine": {"platform": "test", "cpus": 2, "torch": "x"}, "data": data, "runs": runs}


def test_report_from_a_made_up_results_folder(tmp_path):
    results = fake_results(tmp_path / "runs")
    report = tmp_path / "docs" / "STUDY.md"
    write_report(results, tmp_path / "runs", report)
    text = report.read_text()
    assert "`python -m ctdg_train study --seeds 3`" in text
    assert "| acrobot | s-ctdg | 100 | 300 | 0 | 4 |" in text and "| acrobot | oracle | 100 | 200 | 0 | 9 |" in text
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("| ")}
    none, s_ctdg, oracle = (np.array(FINALS[a]) for a in ("none", "s-ctdg", "oracle"))
    assert rows["none"] == f"| none | 3 | {(none + 10).mean():.4g} ± {(none + 10).std():.3g} | " \
                           f"{none.mean():.4g} ± {none.std():.3g} |  |  |  | -57.47 |"
    # s-ctdg's finals are all far above none's: its interval excludes 0; the oracle's spread holds it
    assert rows["s-ctdg"].endswith(f"| {fmt(difference(s_ctdg, none))} | above none | -53.35 |")
    assert f"| {fmt(difference(s_ctdg + 10, none + 10))} |" in rows["s-ctdg"]
    assert rows["oracle"].endswith(f"| {fmt(difference(oracle, none))} | within noise |  |")
    d = difference(oracle, none)
    assert d.low < 0 < d.high
    figure = report.with_name("STUDY-acrobot-d3qn-x1.png")
    assert f"![acrobot, d3qn, budget x1 (1000 steps)]({figure.name})" in text
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_trend_figures_long_title_stays_inside_it(tmp_path):
    title = ("ant, td3bc, budget x10 (30000 steps), WRe-CTDG 5000, S-CTDG 20000 and dynamics 20000 "
             "iterations")
    fig = trend_figure(fake_results(tmp_path)["runs"], title)
    fig.canvas.draw()
    extent = fig.axes[0].title.get_window_extent()
    assert 0 <= extent.x0 and extent.x1 <= fig.bbox.width
    assert fig.axes[0].title.get_text().replace("\n", " ") == title


def test_seeds_that_agree_exactly_have_no_spread():
    same = np.array([43.6332] * 3)
    assert same.std() > 0  # the mean's rounding, which the table must not show as a spread
    assert spread(same) == "43.63 ± 0"
    assert spread(np.array([1.0, 2.0, 4.0])) == f"2.333 ± {np.std([1.0, 2.0, 4.0]):.3g}"


def test_rebuilding_the_report_keeps_the_discussion_and_says_the_cuts(tmp_path):
    results = fake_results(tmp_path / "runs")
    report = tmp_path / "STUDY.md"
    write_report(results, tmp_path / "runs", report)
    assert report.with_name("STUDY-summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    start, end = DISCUSSION
    written = report.read_text().replace(f"{start}\n{end}", f"{start}\nS-CTDG helped here.\n{end}")
    report.write_text(written)
    results["cut"] = [{"row": "acrobot", "budget": 10, "steps": 10_000}]
    results["settings"]["max_steps"] = 5_000
    write_report(results, tmp_path / "runs", report)
    text = report.read_text()
    assert f"{start}\nS-CTDG helped here.\n{end}" in text and text.count(start) == 1
    top = max(results["runs"], key=lambda r: r["final"])
    assert f"| {top['env']} | acrobot | {top['arm']} | d3qn | x1 | {top['seed']} | {top['final']:.4g} |" in text
    assert "Cut for compute (`--max-steps 5000`), every arm alike: acrobot x10 (10000 steps)." in text
    assert "Learners (`--learners`)" not in text
    results["settings"]["learners"] = ["d3qn"]
    write_report(results, tmp_path / "runs", report)
    assert "Learners (`--learners`): d3qn alone, every arm alike" in report.read_text()


def test_a_build_from_another_work_directory_keeps_the_tables_it_does_not_make(tmp_path):
    report = tmp_path / "STUDY.md"
    first = fake_results(tmp_path / "a")
    first["cut"] = [{"row": "acrobot", "budget": 10, "steps": 10_000}]
    first["settings"]["max_steps"] = 5_000
    write_report(first, tmp_path / "a", report)
    # a later command, another work directory: the cut budget, finals 100 higher
    later = fake_results(tmp_path / "b")
    later["command"] = "python -m ctdg_train study --budgets 10"
    for r in later["runs"]:
        r.update(budget=10, steps=10_000, final=r["final"] + 100)
    write_report(later, tmp_path / "b", report)
    title = "acrobot, d3qn, budget x10 (10000 steps)"
    start, end = NOTE
    report.write_text(report.read_text().replace(f"## {title}\n", f"## {title}\n\n{start}\nRun later.\n{end}\n"))
    # the first work directory again, its s-ctdg now level with none
    first["runs"] = [{**r, "final": r["final"] - 300 if r["arm"] == "s-ctdg" else r["final"]} for r in first["runs"]]
    write_report(first, tmp_path / "a", report)
    text = report.read_text()
    assert "1. `python -m ctdg_train study --seeds 3` (work directory" in text
    assert "2. `python -m ctdg_train study --budgets 10` (work directory" in text
    assert "acrobot x10 (10000 steps) (run since by command 2)." in text
    assert "| acrobot (2) | s-ctdg | 100 | 300 | 0 | 4 |" in text and "| acrobot | s-ctdg | 100 | 300 | 0 | 4 |" in text
    # a command's data of a row whose tables another command made since is no longer said
    both = fake_results(tmp_path / "c")
    both["command"] = "python -m ctdg_train study --envs acrobot acrobot-mixed"
    both["runs"] += [{**r, "row": "acrobot-mixed"} for r in both["runs"]]
    both["data"] += [{**d, "row": "acrobot-mixed"} for d in both["data"]]
    write_report(both, tmp_path / "c", tmp_path / "other.md")
    write_report(first, tmp_path / "a", tmp_path / "other.md")
    other = (tmp_path / "other.md").read_text()
    assert "| acrobot-mixed | s-ctdg |" in other and "| acrobot (2) | s-ctdg |" in other and "| acrobot | " not in other
    x1, x10 = text.index("## acrobot, d3qn, budget x1 "), text.index(f"## {title}")
    assert x1 < x10 and text.count("## acrobot, d3qn") == 2
    assert f"## {title}\n\nMade by command 2 above.\n\n{start}\nRun later.\n{end}\n\n| arm |" in text
    tables = json.loads(report.with_suffix(".json").read_text())["tables"]
    assert [t["budget"] for t in tables] == [1, 10]
    none, s_ctdg = (np.array(FINALS[a]) for a in ("none", "s-ctdg"))
    d = difference(s_ctdg - 300, none)
    assert tables[0]["finals"]["s-ctdg"] == [d.mean, d.low, d.high] and d.within_noise
    assert f"| s-ctdg | 3 |" in text and f"| {fmt(d)} | within noise |" in text
    # the best policy is the later command's top run, 100 above the first's
    top = max(later["runs"], key=lambda r: r["final"])
    assert f"| Acrobot-v1 | acrobot | {top['arm']} | d3qn | x10 | {top['seed']} | {top['final']:.4g} |" in text
    run = tmp_path / "b" / top["arm"] / f"seed-{top['seed']}"
    assert f"--run {run} --out d3qn.onnx" in text
    # a command whose tables were all made again keeps its number, so a note's "command 2" stays true
    later["command"] = "python -m ctdg_train study --budgets 10 --seeds 3"
    write_report(later, tmp_path / "b", report)
    text = report.read_text()
    assert "2. `python -m ctdg_train study --budgets 10` (work directory" in text
    assert "3. `python -m ctdg_train study --budgets 10 --seeds 3`" in text
    assert text.count("Its tables have all been made again since.") == 1
    assert text.index("Its tables have all been made again since.") < text.index("3. `python")
    assert f"## {title}\n\nMade by command 3 above.\n\n{start}\nRun later.\n{end}" in text and "Searched:" not in text
    # a rebuild from the record alone, with no runs, lists no command of its own
    write_report({"command": "rebuild", "machine": {}, "settings": {}, "data": [], "runs": []}, tmp_path, report)
    assert report.read_text() == text
    # a table spliced in without its runs is kept, and the best policy is not searched for in it
    record = json.loads(report.with_suffix(".json").read_text())
    record["tables"][1]["top"] = None
    report.with_suffix(".json").write_text(json.dumps(record))
    write_report(first, tmp_path / "a", report)
    text = report.read_text()
    assert "Searched: 1 of the 2 tables, those whose top run the record holds;" in text
    top = max(first["runs"], key=lambda r: r["final"])
    assert f"| Acrobot-v1 | acrobot | {top['arm']} | d3qn | x1 | {top['seed']} |" in text
    assert text.count("## acrobot, d3qn") == 2


def test_a_damaged_record_is_refused_and_the_report_left_as_it_was(tmp_path):
    report = tmp_path / "STUDY.md"
    write_report(fake_results(tmp_path / "a"), tmp_path / "a", report)
    before = report.read_text()
    report.with_suffix(".json").write_text('{"commands": [')
    with pytest.raises(ValueError, match="STUDY.json: not the report's record"):
        write_report(fake_results(tmp_path / "b"), tmp_path / "b", report)
    assert report.read_text() == before


def test_tables_whose_generators_trained_for_other_iterations_are_other_tables(tmp_path):
    report = tmp_path / "STUDY.md"
    cut = fake_results(tmp_path / "a")
    cut["generators"] = {"wre-ctdg": 5_000, "s-ctdg": 20_000, "dynamics": 20_000}
    write_report(cut, tmp_path / "a", report)
    thesis = fake_results(tmp_path / "b")
    thesis["command"] = "python -m ctdg_train study --seeds 3 --s-ctdg-iterations 100000"
    thesis["runs"] = [{**r, "final": r["final"] + 100} for r in thesis["runs"]]
    write_report(thesis, tmp_path / "b", report)
    text = report.read_text()
    # the title names only the generators its arms have (s-ctdg here), the figure the same
    named = "acrobot, d3qn, budget x1 (1000 steps), S-CTDG 20000 iterations"
    assert f"## {named}\n" in text and f"![{named}](STUDY-acrobot-d3qn-x1-g20000.png)" in text
    assert "## acrobot, d3qn, budget x1 (1000 steps)\n" in text and "(STUDY-acrobot-d3qn-x1.png)" in text
    tables = json.loads(report.with_suffix(".json").read_text())["tables"]
    assert [(t["title"], t["generators"]) for t in tables] == [
        (named, {"s-ctdg": 20_000}), ("acrobot, d3qn, budget x1 (1000 steps)", None)]
    assert all((tmp_path / t["figure"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for t in tables)
    # a build again at the cut iterations replaces its own table, not the thesis' one
    cut["runs"] = [{**r, "final": r["final"] - 300 if r["arm"] == "s-ctdg" else r["final"]} for r in cut["runs"]]
    write_report(cut, tmp_path / "a", report)
    tables = json.loads(report.with_suffix(".json").read_text())["tables"]
    assert [t["title"] for t in tables] == [named, "acrobot, d3qn, budget x1 (1000 steps)"]
    s_ctdg, none = (np.array(FINALS[a]) for a in ("s-ctdg", "none"))
    d, thesis_d = difference(s_ctdg - 300, none), difference(s_ctdg + 100, none + 100)
    assert tables[0]["finals"]["s-ctdg"] == [d.mean, d.low, d.high]
    assert tables[1]["finals"]["s-ctdg"] == [thesis_d.mean, thesis_d.low, thesis_d.high]


def test_a_command_names_its_generators_iterations_where_they_are_not_the_thesis(tmp_path):
    assert generator_iterations(settle(Args(out=str(tmp_path)))) == {"wre-ctdg": 10_000, "s-ctdg": 100_000,
                                                                     "dynamics": 100_000}
    args = settle(Args(out=str(tmp_path), s_ctdg_iterations=20_000, wre_iterations=5_000))
    assert generator_iterations(args) == {"wre-ctdg": 5_000, "s-ctdg": 20_000, "dynamics": 20_000}
    stages = {s.name: s.argv for s in generator_stages(args, "acrobot", "dynamics", tmp_path, "ctdg-infer")}
    train = stages["acrobot-dynamics-train"]
    assert train[train.index("--iterations") + 1] == "20000"


def test_max_steps_cuts_a_budget_for_every_arm(tmp_path):
    args = settle(Args(out=str(tmp_path), envs=("acrobot", "diabetes"), seeds=2, budgets=(1, 10), max_steps=10_000))
    names = [s.name for row in args.envs for s in policy_stages(args, row, tmp_path)]
    assert "acrobot-oracle-cql-x10-s1" in names and "diabetes-none-d3qn-x1-s0" in names
    assert not [n for n in names if n.startswith("diabetes") and "-x10-" in n]
    assert budgets(args, "acrobot") == [1, 10] and budgets(args, "diabetes") == [1]
    ablations = settle(Args(out=str(tmp_path), seeds=3, ablation_seeds=2, budgets=(1, 10), ablation_budgets=(1,)))
    assert budgets(ablations, "acrobot-mixed-n1000") == [1] and budgets(ablations, "acrobot-mixed") == [1, 10]
    names = [s.name for s in policy_stages(ablations, "acrobot-mixed-n1000", tmp_path)]
    # a table at a time, each seed over every arm: a study stopped part way never lacks an arm
    assert names == [f"acrobot-mixed-n1000-{a}-{l}-x1-s{s}" for l in ("d3qn", "cql") for s in (0, 1) for a in ARMS]


def test_learners_restricts_every_row_and_refuses_a_row_it_leaves_empty(tmp_path):
    args = settle(Args(out=str(tmp_path), envs=("ant", "halfcheetah"), seeds=2, budgets=(10,), learners=("td3bc",)))
    stages = [s for row in args.envs for s in policy_stages(args, row, tmp_path)]
    assert {s.argv[0] for s in stages} == {"td3bc"} and len(stages) == 2 * 2 * len(ARMS)  # rows x seeds x arms
    assert "--learners td3bc" in command_line(args)
    with pytest.raises(ValueError, match="none of them trains on acrobot's actions"):
        settle(Args(out=str(tmp_path), envs=("ant", "acrobot"), learners=("td3bc",)))


def test_a_rows_learners_follow_its_envs_action_space():
    assert {env: action_kind(env) for env in ENVS} == {
        "acrobot": "discrete", "diabetes": "discrete", "halfcheetah": "box", "ant": "box"}
    args = settle(Args(out="unused"))
    assert learners(args, "diabetes") == ["d3qn", "cql"] and learners(args, "halfcheetah") == ["td3", "td3bc"]


def test_ablation_rows_make_their_data_and_arms(tmp_path):
    args = settle(Args(out=str(tmp_path), seeds=5, ablation_seeds=3))
    assert args.envs == tuple(ROWS) and args.arms == ARMS
    stages = {s.name: s.argv for s in data_stages(args, "acrobot-mixed-gt10", tmp_path)}
    assert sorted(stages) == ["acrobot-mixed-gt10-collect", "acrobot-mixed-gt10-subset"]  # no oracle arm here
    collect = stages["acrobot-mixed-gt10-collect"]
    assert collect[collect.index("--behaviour") + 1] == "mixed:0.3"
    subset = stages["acrobot-mixed-gt10-subset"]
    assert subset[subset.index("--transitions") + 1] == "10000"
    assert subset[subset.index("--ground-truth-share") + 1] == "0.1"
    assert row_arms(args, "acrobot-mixed-gt10") == ["none", "s-ctdg"] and row_arms(args, "acrobot") == list(ARMS)
    assert (seeds(args, "acrobot-mixed-gt10"), seeds(args, "acrobot-mixed")) == (3, 5)
    assert len(policy_stages(args, "acrobot-mixed-gt10", tmp_path)) == 2 * 2 * 3 * 2  # learners x budgets x seeds x arms
    n10 = {s.name: s.argv for s in data_stages(args, "diabetes-n10", tmp_path)}["diabetes-n10-subset"]
    assert n10[n10.index("--transitions") + 1] == "10" and "--ground-truth-share" not in n10
    std = {s.name: s.argv for s in data_stages(args, "acrobot-mixed-std0.1", tmp_path)}["acrobot-mixed-std0.1-collect"]
    assert std[std.index("--noise-std") + 1] == "0.1"
    learner = [s for s in policy_stages(args, "halfcheetah", tmp_path) if "-oracle-" in s.name]
    assert {s.argv[0] for s in learner} == {"td3", "td3bc"}
    assert {s.argv[s.argv.index("--steps") + 1] for s in learner} == {"2000", "20000"}  # thesis' x1 and x10
    assert all(s.argv[s.argv.index("--data") + 1].endswith("halfcheetah/oracle.mcap") for s in learner)


def test_diabetes_figures_by_an_independent_loop(diabetes_d3qn):
    """The final policy's subjects replayed here with the exported ONNX file and a loop of our
    own: each subject i is DiabetesEnv reset with seed 10 000 + i, its exact state the policy's input."""
    run_dir, model_path, _ = diabetes_d3qn
    figures = diabetes_figures(run_dir, "d3qn")
    session = ort.InferenceSession(str(model_path))
    episodes = d3qn.load_checkpoint(run_dir)[1]["eval"]["episodes"]
    ys, returns, actions = [], [], []
    for i in range(episodes):
        env = DiabetesEnv()
        obs, _ = env.reset(seed=10_000 + i)
        total, done = 0.0, False
        while not done:
            (a,) = session.run(["action"], {"state": obs[None, None, :].astype(np.float32)})[0]
            actions.append(int(a))
            obs, reward, done, _, _ = env.step(int(a))
            total += reward
        ys.append(float(obs[2]))
        returns.append(total)
    assert figures["mean_y"] == pytest.approx(np.mean(ys), rel=1e-6)
    assert figures["median_return"] == pytest.approx(np.median(returns), rel=1e-6)
    assert figures["treats"] == pytest.approx(np.mean(actions)) and len(actions) == 2 * episodes
    # it treats at visit 1 (test_policy), so E[Y] is at most 1.35 where never treating's is 2.1 (Eq. 4.5);
    # 400 subjects: standard error about 0.03
    assert figures["mean_y"] < 1.5


def test_quick_fills_in_only_what_was_left_unset(tmp_path):
    args = settle(Args(out=str(tmp_path), quick=True, eval_episodes=50, arms=("none", "oracle")))
    assert (args.eval_episodes, args.arms, args.envs, args.seeds, args.subset) == (50, ("none", "oracle"),
                                                                                  ("acrobot",), 1, 1100)


def test_generator_arms_need_the_binary(tmp_path):
    with pytest.raises(FileNotFoundError, match="no ctdg-infer binary"):
        cli(["study", "--quick", "--out", str(tmp_path), "--ctdg-infer", str(tmp_path / "missing")])


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    argv = ["study", "--quick", "--out", str(root / "runs"), "--report", str(root / "STUDY.md"),
            "--ctdg-infer", str(ctdg_infer())]
    cli(argv)
    return root, argv


def test_quick_runs_every_stage(quick):
    root, _ = quick
    results = json.loads((root / "runs" / "results.json").read_text())
    runs = results["runs"]
    assert sorted((r["arm"], r["learner"]) for r in runs) == [("none", "cql"), ("none", "d3qn"),
                                                              ("s-ctdg", "cql"), ("s-ctdg", "d3qn")]
    assert all(r["steps"] == 20 and r["seed"] == 0 and r["best"] >= r["final"] for r in runs)
    data = {d["arm"]: d for d in results["data"]}
    assert data["none"]["observed"] == data["s-ctdg"]["observed"] == 1100 and data["none"]["generated"] == 0
    assert data["s-ctdg"]["generated"] == 3 * 1100  # factor 4: three generated per observed
    assert "--quick" not in results["command"] and "--subset 1100" in results["command"]
    assert results["generators"] == {"wre-ctdg": 40, "s-ctdg": 40, "dynamics": 40}  # --quick's, not the thesis'
    text = (root / "STUDY.md").read_text()
    assert "## acrobot, d3qn, budget x1 (20 steps), S-CTDG 40 iterations\n" in text
    assert "## acrobot, cql, budget x1 (20 steps), S-CTDG 40 iterations\n" in text
    augment = json.loads((root / "runs" / "stamps" / "acrobot-s-ctdg-augment.json").read_text())
    assert augment["program"] == str(ctdg_infer().resolve()) and augment["argv"][0] == "augment"
    # the S-CTDG arm was made from the subset alone, with its termination head
    train = json.loads((root / "runs" / "stamps" / "acrobot-s-ctdg-train.json").read_text())["argv"]
    assert train[train.index("--data") + 1].endswith("acrobot/subset.mcap") and "--terminated-head" in train


def test_quick_resumes_without_redoing_anything(quick, capsys):
    root, argv = quick
    stamps = {p.name: p.stat().st_mtime_ns for p in (root / "runs" / "stamps").iterdir()}
    capsys.readouterr()
    cli(argv)
    out = capsys.readouterr().out
    assert "running" not in out and out.count("up to date") == len(stamps)
    assert "4 of 4 policy runs finished" in out
    assert {p.name: p.stat().st_mtime_ns for p in (root / "runs" / "stamps").iterdir()} == stamps
