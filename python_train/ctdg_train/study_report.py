"""The study's report (study.py): per row, learner and budget, each arm's returns over seeds and
its difference from `none` with a bootstrap interval (stats.py), beside the thesis' Table 5.3,
the generated transitions' terminations beside the oracle's, and one reward-trend figure per
table (mean and std band over seeds per arm, like the thesis' Figures 5.7-5.10); for Diabetes
also the policies' mean Y, median return and share of treating decisions; and a summary figure
of every table's differences from `none`. Built from results.json alone (and the logs it names),
so it can be rebuilt without training anything; the discussion, written by hand between the
DISCUSSION markers of an existing report, is kept when it is rebuilt. Imported lazily by
study.py: matplotlib is needed only here."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .checkpoint import write_atomically  # noqa: E402
from .report import read_log  # noqa: E402
from .stats import difference  # noqa: E402

# Thesis Table 5.3, best reward (none, WRe-CTDG, S-CTDG), the thesis' learner at its step count.
THESIS_BEST = {"acrobot": (-57.47, -55.90, -53.35), "halfcheetah": (8.19, 74.13, 256.09),
               "ant": (27.06, 25.28, 168.54), "diabetes": (0.04, 0.06, 0.12)}
THESIS_LEARNERS = ("d3qn", "td3")
OPTIMUM_Y = 1.05  # Eq. 4.5: E[Y] when always treating, the lowest of the four treatment sequences
DISCUSSION = ("<!-- discussion: written by hand, kept when the report is rebuilt -->", "<!-- /discussion -->")


def reading(d) -> str:
    if d is None:
        return "one seed: no interval"
    if d.within_noise:
        return "within noise"
    return "above none" if d.low > 0 else "below none"


def interval(values, reference):
    """The bootstrap difference, or None where an arm has one seed."""
    return difference(values, reference) if len(values) > 1 and len(reference) > 1 else None


def fmt(d) -> str:
    return "n/a" if d is None else f"{d.mean:+.4g} [{d.low:+.4g}, {d.high:+.4g}]"


def table(runs: list[dict], row: str, learner: str, budget: int) -> list[str]:
    arms = list(dict.fromkeys(r["arm"] for r in runs))
    by_arm = {a: [r for r in runs if r["arm"] == a] for a in arms}
    thesis = THESIS_BEST.get(row) if learner in THESIS_LEARNERS and budget == 1 else None
    diabetes = "mean_y" in runs[0]
    lines = ["| arm | seeds | best: mean ± std | final: mean ± std | best − none [95%] | final − none [95%] | "
             "final vs none |" + (" thesis best |" if thesis else "")
             + (f" mean Y (optimum {OPTIMUM_Y}) | median return | decisions that treat |" if diabetes else ""),
             "|---|---|---|---|---|---|---|" + ("---|" if thesis else "") + ("---|---|---|" if diabetes else "")]
    none = by_arm.get("none")
    for arm in arms:
        best, final = (np.array([r[k] for r in by_arm[arm]]) for k in ("best", "final"))
        if none and arm != "none":
            d_best = interval(best, [r["best"] for r in none])
            d_final = interval(final, [r["final"] for r in none])
            diffs = [fmt(d_best), fmt(d_final), reading(d_final)]
        else:
            diffs = ["", "", ""]
        cells = [arm, str(len(best)), f"{best.mean():.4g} ± {best.std():.3g}", f"{final.mean():.4g} ± {final.std():.3g}",
                 *diffs]
        if thesis:
            cells.append({"none": f"{thesis[0]}", "wre-ctdg": f"{thesis[1]}", "s-ctdg": f"{thesis[2]}"}.get(arm, ""))
        if diabetes:
            y, median, treats = (np.array([r[k] for r in by_arm[arm]]) for k in ("mean_y", "median_return", "treats"))
            cells += [f"{y.mean():.4g} ± {y.std():.3g}", f"{median.mean():.4g} ± {median.std():.3g}",
                      f"{treats.mean():.1%}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot_trends(runs: list[dict], title: str, path: Path) -> None:
    """Evaluation return (mean over episodes) against steps: per arm the mean over seeds and a
    band of ± one std over seeds."""
    fig, ax = plt.subplots(figsize=(6.5, 3.8), constrained_layout=True)
    for arm in dict.fromkeys(r["arm"] for r in runs):
        logs = [read_log(Path(r["log"])) for r in runs if r["arm"] == arm]
        step = np.array(logs[0]["step"])
        curves = np.array([log["eval_return_mean"] for log in logs])
        mean, std = curves.mean(0), curves.std(0)
        ax.plot(step, mean, marker="o", markersize=3, label=f"{arm} ({len(logs)} seeds)")
        ax.fill_between(step, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("training step")
    ax.set_ylabel("evaluation return")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=90)
    plt.close(fig)
    write_atomically(path, png.getvalue())


def plot_summary(runs: list[dict], path: Path) -> None:
    """Per table (row, learner, budget) a panel: each arm's final return minus none's, with its
    95% bootstrap interval over seeds, so every comparison of the study reads off one figure."""
    keys = list(dict.fromkeys((r["row"], r["learner"], r["budget"]) for r in runs))
    cols = min(3, len(keys))
    rows = -(-len(keys) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.6 * rows), constrained_layout=True, squeeze=False)
    for ax, (row, learner, budget) in zip(axes.flat, keys):
        group = [r for r in runs if (r["row"], r["learner"], r["budget"]) == (row, learner, budget)]
        none = [r["final"] for r in group if r["arm"] == "none"]
        arms = [a for a in dict.fromkeys(r["arm"] for r in group) if a != "none"]
        for i, arm in enumerate(arms):
            d = interval([r["final"] for r in group if r["arm"] == arm], none) if none else None
            if d is not None:
                ax.errorbar([d.mean], [i], xerr=[[d.mean - d.low], [d.high - d.mean]], fmt="o", capsize=3,
                            color="tab:green" if d.low > 0 else "tab:red" if d.high < 0 else "tab:gray")
        ax.axvline(0, color="black", lw=0.8)
        ax.set_yticks(range(len(arms)), arms, fontsize=8)
        ax.set_ylim(-0.7, len(arms) - 0.3)
        ax.set_title(f"{row}, {learner}, x{budget}", fontsize=9)
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(alpha=0.3, axis="x")
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.supxlabel("final return − none's (95% bootstrap over seeds; grey: holds 0)", fontsize=9)
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=90)
    plt.close(fig)
    write_atomically(path, png.getvalue())


def best_runs(runs: list[dict]) -> list[dict]:
    """Per env the run with the highest final return (the last evaluation's mean: the policy a
    run ends with, which is what export ships), over every row, arm, learner and budget; a
    re-evaluation on fresh episodes then says how much of that came from the choice itself."""
    best: dict[str, dict] = {}
    for r in runs:
        if r["env"] not in best or r["final"] > best[r["env"]]["final"]:
            best[r["env"]] = r
    return list(best.values())


def discussion(path: Path) -> list[str]:
    """The hand-written discussion of an existing report at `path`, markers included, else empty markers."""
    text = path.read_text() if path.exists() else ""
    start, end = text.find(DISCUSSION[0]), text.find(DISCUSSION[1])
    if start < 0 or end < start:
        return [DISCUSSION[0], DISCUSSION[1]]
    return text[start:end + len(DISCUSSION[1])].splitlines()


def cuts(results: dict, settings: dict) -> list[str]:
    """What --max-steps and --learners left out, said before any table."""
    said = []
    if results.get("cut"):
        rows = ", ".join(f"{c['row']} x{c['budget']} ({c['steps']} steps)" for c in results["cut"])
        said.append(f"Cut for compute (`--max-steps {settings['max_steps']}`), every arm alike: {rows}.")
    if settings.get("learners"):
        said.append(f"Learners (`--learners`): {', '.join(settings['learners'])} alone, every arm alike; "
                    "the others of each action space were not run.")
    return [line for s in said for line in (s, "")]


def write_report(results: dict, out: Path, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    runs, s = results["runs"], results["settings"]
    m = results["machine"]
    lines = ["# The study: do counterfactuals make better offline policies?", "",
             f"Made by `{results['command']}` (work directory `{out}`; every stage's command is in its "
             f"stamp, `stamps/*.json`, and its output in `logs/`), on {m['platform']}, {m['cpus']} CPUs, "
             f"torch {m['torch']}.", "",
             "Every generator was trained on its row's subset alone (the first observed transitions of the "
             "row's dataset, as many as `none` holds below) and applied to it by `ctdg-infer augment`; "
             "`oracle` adds the simulator's recorded ground truth of the same transitions. Learners were "
             "trained from seeds 0, 1, ... (each table gives the count) and evaluated on the same episodes "
             "(eval seed 10 000). "
             "`best` is the best evaluation episode of a run (the thesis' Table 5.3 metric), `final` the last "
             "evaluation's mean over its episodes; the intervals are 95% percentile bootstraps over seeds "
             "(stats.difference). An interval that holds 0 is within noise. A generated transition "
             "terminates where the model's cf_terminated says so (S-CTDG with its head, dynamics), else "
             "where its source does (WRe-CTDG; contract §1.4).", "",
             *cuts(results, s), "## Data per arm", "",
             "| row | arm | observed | generated | observed terminating | generated terminating |",
             "|---|---|---|---|---|---|"]
    for d in results["data"]:
        lines.append(f"| {d['row']} | {d['arm']} | {d['observed']} | {d['generated']} | "
                     f"{d['observed_terminated']} | {d['generated_terminated']} |")
    lines += ["", "## Best policy per env", "",
              "The run with the highest final return per env; `ship` is its export, to be re-evaluated on "
              "fresh episodes before it replaces a shipped policy.", "",
              "| env | row | arm | learner | budget | seed | final | best | ship |", "|---|---|---|---|---|---|---|---|---|"]
    for r in best_runs(runs):
        lines.append(f"| {r['env']} | {r['row']} | {r['arm']} | {r['learner']} | x{r['budget']} | {r['seed']} | "
                     f"{r['final']:.4g} | {r['best']:.4g} | `python -m ctdg_train export --run "
                     f"{Path(r['log']).parent} --out {r['learner']}.onnx` |")
    summary = path.with_name(f"{path.stem}-summary.png")
    plot_summary(runs, summary)
    lines += ["", "## Summary", "", f"![every table's final return minus none's]({summary.name})", "",
              *discussion(path)]
    keys = list(dict.fromkeys((r["row"], r["learner"], r["budget"]) for r in runs))
    for row, learner, budget in keys:
        group = [r for r in runs if (r["row"], r["learner"], r["budget"]) == (row, learner, budget)]
        title = f"{row}, {learner}, budget x{budget} ({group[0]['steps']} steps)"
        figure = path.with_name(f"{path.stem}-{row}-{learner}-x{budget}.png")
        plot_trends(group, title, figure)
        lines += ["", f"## {title}", "", *table(group, row, learner, budget), "", f"![{title}]({figure.name})"]
    write_atomically(path, "\n".join(lines) + "\n")
