"""The study's report (study.py): per row, learner and budget, each arm's returns over seeds and
its difference from `none` with a bootstrap interval (stats.py), beside the thesis' Table 5.3,
the generated transitions' terminations beside the oracle's, and one reward-trend figure per
table (mean and std band over seeds per arm, like the thesis' Figures 5.7-5.10); for Diabetes
also the policies' mean Y, median return and share of treating decisions; and a summary figure
of every table's differences from `none`. Built from results.json alone (and the logs it names),
so it can be rebuilt without training anything.

A report gathers work directories: its record (STUDY.json beside STUDY.md) keeps each table's
rows, differences and top run with the command that made it, so a build from one work
directory replaces the tables it makes and keeps the others, and the summary covers them all.
Commands keep their numbers: one whose tables were all made again stays listed, and says so.
Text written by hand is kept when the report is rebuilt: the discussion, between the DISCUSSION
markers, and a note on a table, between the NOTE markers under its heading. Imported lazily by
study.py: matplotlib (figures.py) is needed only here."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np

from .checkpoint import read_log, write_atomically
from .figures import plt, save_figure
from .stats import difference
from .study import THESIS_ITERATIONS

# Thesis Table 5.3, best reward (none, WRe-CTDG, S-CTDG), the thesis' learner at its step count.
THESIS_BEST = {"acrobot": (-57.47, -55.90, -53.35), "halfcheetah": (8.19, 74.13, 256.09),
               "ant": (27.06, 25.28, 168.54), "diabetes": (0.04, 0.06, 0.12)}
THESIS_LEARNERS = ("d3qn", "td3")
GENERATOR_NAMES = {"wre-ctdg": "WRe-CTDG", "s-ctdg": "S-CTDG", "dynamics": "dynamics"}
OPTIMUM_Y = 1.05  # Eq. 4.5: E[Y] when always treating, the lowest of the four treatment sequences
DISCUSSION = ("<!-- discussion: written by hand, kept when the report is rebuilt -->", "<!-- /discussion -->")
NOTE = ("<!-- note: written by hand, kept when the report is rebuilt -->", "<!-- /note -->")


def reading(d) -> str:
    if d is None:
        return "one seed: no interval"
    if d.within_noise:
        return "within noise"
    return "above none" if d.low > 0 else "below none"


def interval(values, reference):
    """The bootstrap difference, or None where an arm has one seed."""
    return difference(values, reference) if len(values) > 1 and len(reference) > 1 else None


def spaced(n: int) -> str:
    """An integer the way the thesis prints it: 100 000."""
    return f"{n:,}".replace(",", " ")


def fmt(d) -> str:
    return "n/a" if d is None else f"{d.mean:+.4g} [{d.low:+.4g}, {d.high:+.4g}]"


def spread(values: np.ndarray) -> str:
    """Mean ± std over seeds. Seeds that agree exactly have a std of 0, not the rounding error that
    np.std can leave on equal values."""
    std = 0.0 if np.all(values == values[0]) else values.std()
    return f"{values.mean():.4g} ± {std:.3g}"


def table(runs: list[dict], row: str, learner: str, budget: int) -> tuple[list[str], dict]:
    """A table's Markdown rows, and per arm but none its final difference from none as
    [mean, low, high] (None with one seed or without none), for the record."""
    arms = list(dict.fromkeys(r["arm"] for r in runs))
    by_arm = {a: [r for r in runs if r["arm"] == a] for a in arms}
    thesis = THESIS_BEST.get(row) if learner in THESIS_LEARNERS and budget == 1 else None
    diabetes = "mean_y" in runs[0]
    lines = ["| arm | seeds | best: mean ± std | final: mean ± std | best − none [95%] | final − none [95%] | "
             "final vs none |" + (" thesis best |" if thesis else "")
             + (f" mean Y (optimum {OPTIMUM_Y}) | median return | decisions that treat |" if diabetes else ""),
             "|---|---|---|---|---|---|---|" + ("---|" if thesis else "") + ("---|---|---|" if diabetes else "")]
    none, finals = by_arm.get("none"), {}
    for arm in arms:
        best, final = (np.array([r[k] for r in by_arm[arm]]) for k in ("best", "final"))
        if none and arm != "none":
            d_best = interval(best, [r["best"] for r in none])
            d_final = interval(final, [r["final"] for r in none])
            diffs = [fmt(d_best), fmt(d_final), reading(d_final)]
            finals[arm] = None if d_final is None else [d_final.mean, d_final.low, d_final.high]
        else:
            diffs = ["", "", ""]
            if arm != "none":
                finals[arm] = None
        cells = [arm, str(len(best)), spread(best), spread(final), *diffs]
        if thesis:
            cells.append({"none": f"{thesis[0]}", "wre-ctdg": f"{thesis[1]}", "s-ctdg": f"{thesis[2]}"}.get(arm, ""))
        if diabetes:
            y, median, treats = (np.array([r[k] for r in by_arm[arm]]) for k in ("mean_y", "median_return", "treats"))
            cells += [spread(y), spread(median), f"{treats.mean():.1%}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines, finals


def trend_figure(runs: list[dict], title: str) -> plt.Figure:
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
    ax.set_title(textwrap.fill(title, 72), fontsize=10)  # a title naming the iterations is wider than the axes
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def plot_summary(tables: list[dict], path: Path) -> None:
    """Per table a panel: each arm's final return minus none's, with its 95% bootstrap interval
    over seeds (the record's `finals`), so every comparison of the report reads off one figure."""
    cols = min(4, len(tables))
    rows = -(-len(tables) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.3 * rows), constrained_layout=True, squeeze=False)
    for ax, t in zip(axes.flat, tables):
        arms = list(t["finals"])
        for i, d in enumerate(t["finals"].values()):
            if d is not None:
                mean, low, high = d
                ax.errorbar([mean], [i], xerr=[[mean - low], [high - mean]], fmt="o", capsize=3,
                            color="tab:green" if low > 0 else "tab:red" if high < 0 else "tab:gray")
        ax.axvline(0, color="black", lw=0.8)
        ax.set_yticks(range(len(arms)), arms, fontsize=8)
        ax.set_ylim(-0.7, len(arms) - 0.3)
        # the generators' iterations in thousands where the title names them (`names`)
        iterations = t.get("generators") and ", g " + "/".join(f"{n / 1000:g}k" for n in t["generators"].values())
        ax.set_title(f"{t['row']}, {t['learner']}, x{t['budget']}{iterations or ''}", fontsize=8.5)
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(alpha=0.3, axis="x")
    for ax in list(axes.flat)[len(tables):]:
        ax.axis("off")
    fig.supxlabel("final return − none's (95% bootstrap over seeds; grey: holds 0); g: the generators' "
                  "iterations, in their table's order", fontsize=9)
    save_figure(fig, path)


def names(row: str, learner: str, budget: int, steps: int, generators: dict[str, int] | None) -> tuple[str, str]:
    """A table's title, which keys it in the record, and its figure's name, with its generators'
    iterations where they are not the thesis'."""
    title, name = f"{row}, {learner}, budget x{budget} ({steps} steps)", f"{row}-{learner}-x{budget}"
    if generators:
        said = [f"{GENERATOR_NAMES[a]} {n}" for a, n in generators.items()]
        title += ", " + " and ".join(filter(None, [", ".join(said[:-1]), said[-1]])) + " iterations"
        name += "-g" + "-".join(map(str, generators.values()))
    return title, name


def built_table(group: list[dict], made_by: str, generators: dict[str, int] | None, path: Path) -> dict:
    """One table of the record from its runs: its Markdown rows and trend figure (drawn here,
    from the runs' logs), each arm's final difference from none, and its top run (the highest
    final return: the policy a run ends with, which is what export ships). Title and figure name
    the iterations of the table's generators where the command's are not the thesis' (`generators`,
    study.collect_results)."""
    row, learner, budget = group[0]["row"], group[0]["learner"], group[0]["budget"]
    arms = dict.fromkeys(r["arm"] for r in group)
    generators = {a: n for a, n in (generators or {}).items() if a in arms} or None
    title, name = names(row, learner, budget, group[0]["steps"], generators)
    figure = path.with_name(f"{path.stem}-{name}.png")
    save_figure(trend_figure(group, title), figure)
    lines, finals = table(group, row, learner, budget)
    top = max(group, key=lambda r: r["final"])
    return {"row": row, "learner": learner, "budget": budget, "generators": generators, "title": title,
            "made_by": made_by, "lines": lines, "figure": figure.name, "finals": finals,
            "top": {**{k: top[k] for k in ("env", "arm", "seed", "final", "best")}, "run": str(Path(top["log"]).parent)}}


def merged(kept: list[dict], built: list[dict]) -> list[dict]:
    """The record's tables after a build: a table built again takes its old place, a new one
    follows the last table of its row (else the end), every other one is kept."""
    fresh = {t["title"]: t for t in built}
    tables = [fresh.pop(t["title"], t) for t in kept]
    for t in fresh.values():
        same_row = [i for i, k in enumerate(tables) if k["row"] == t["row"]]
        tables.insert(same_row[-1] + 1 if same_row else len(tables), t)
    return tables


def best_runs(tables: list[dict]) -> list[dict]:
    """Per env the top run of the record's tables with the highest final return, over every
    row, arm, learner and budget; a re-evaluation on fresh episodes then says how much of that
    came from the choice itself."""
    best: dict[str, dict] = {}
    for t in tables:
        top = t["top"] and {**t["top"], "row": t["row"], "learner": t["learner"], "budget": t["budget"]}
        if top and (top["env"] not in best or top["final"] > best[top["env"]]["final"]):
            best[top["env"]] = top
    return list(best.values())


def notes(path: Path) -> dict[str, list[str]]:
    """Per table title the hand-written note of an existing report at `path`, markers included."""
    found, title, note = {}, None, None
    for line in (path.read_text() if path.exists() else "").splitlines():
        if line.startswith("## ") and note is None:
            title = line[3:]
        elif line == NOTE[0]:
            note = [line]
        elif note is not None:
            note.append(line)
            if line == NOTE[1]:
                found[title], note = note, None
    return found


def discussion(path: Path) -> list[str]:
    """The hand-written discussion of an existing report at `path`, markers included, else empty markers."""
    text = path.read_text() if path.exists() else ""
    start, end = text.find(DISCUSSION[0]), text.find(DISCUSSION[1])
    if start < 0 or end < start:
        return [DISCUSSION[0], DISCUSSION[1]]
    return text[start:end + len(DISCUSSION[1])].splitlines()


def cuts(commands: list[dict], tables: list[dict]) -> list[str]:
    """What --max-steps and --learners left out, said before any table: a cut budget that
    another command has run since is said so."""
    def since(cut: dict) -> str:
        made = {t["made_by"] for t in tables if (t["row"], t["budget"]) == (cut["row"], cut["budget"])}
        numbers = [str(i) for i, k in enumerate(commands, 1) if k["command"] in made]
        return f" (run since by command{'s' if len(numbers) > 1 else ''} {', '.join(numbers)})" if numbers else ""

    said = []
    for number, c in enumerate(commands, 1):
        by = f"Command {number}: " if len(commands) > 1 else ""
        if c["cut"]:
            rows = ", ".join(f"{cut['row']} x{cut['budget']} ({cut['steps']} steps){since(cut)}" for cut in c["cut"])
            said.append(f"{by}Cut for compute (`--max-steps {c['max_steps']}`), every arm alike: {rows}.")
        if c["learners"]:
            said.append(f"{by}Learners (`--learners`): {', '.join(c['learners'])} alone, every arm alike; "
                        "the others of each action space were not run.")
    return [line for s in said for line in (s, "")]


def machine(m: dict) -> str:
    """Where a command ran, as far as its record says (a table spliced in by hand may lack a field)."""
    cpus = m.get("cpu")
    if m.get("cpus"):
        cpus = f"{m['cpus']} CPUs" + (f" ({cpus})" if cpus else "")
    return ", ".join(part for part in (m.get("platform"), cpus, m.get("torch") and f"torch {m['torch']}") if part)


def read_record(path: Path) -> dict:
    """What an earlier build of the report at `path` holds (its record, `path` with .json):
    the commands that made it and, per table, its rows, figure, differences and top run."""
    record = path.with_suffix(".json")
    if not record.exists():
        return {"commands": [], "tables": []}
    try:
        return json.loads(record.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{record}: not the report's record ({e}); restore it or move it and the report away") from e


def write_report(results: dict, out: Path, path: Path) -> None:
    """The report at `path` with the tables of `results` (one work directory's) in it: every
    table of an earlier build that these results do not make again is kept, with the command
    that made it, so a report can gather work directories run on different machines. The
    report's record (`path` with .json) says what it holds; Markdown and record are rebuilt
    together, and the hand-written discussion and notes are kept."""
    path.parent.mkdir(parents=True, exist_ok=True)
    s = results["settings"]
    command = {"command": results["command"], "out": str(out), "machine": results["machine"],
               "max_steps": s.get("max_steps"), "learners": s.get("learners"), "cut": results.get("cut", []),
               "data": results["data"]}
    record = read_record(path)
    groups = {}
    for r in results["runs"]:
        groups.setdefault((r["row"], r["learner"], r["budget"]), []).append(r)
    built = [built_table(g, results["command"], results.get("generators"), path) for g in groups.values()]
    tables = merged(record["tables"], built)
    # numbered in the order they joined the report and kept when their tables are made again, so a
    # note's "command 3" stays true; a build that makes no table (a rebuild from the record) joins none
    known = {c["command"]: c for c in record["commands"]} | ({results["command"]: command} if built else {})
    commands = list(known.values())
    number = {c["command"]: i for i, c in enumerate(commands, 1)}
    made = {t["made_by"] for t in tables}
    lines = ["# The study: do counterfactuals make better offline policies?", "",
             "Made by the command" + ("s" if len(commands) > 1 else "") + " below, each with its work directory "
             "(every stage's command is in its stamp, `stamps/*.json`, and its output in `logs/`)"
             + ("; a table made by another than the first says which" if len(commands) > 1 else "")
             + f". The report's record, `{path.with_suffix('.json').name}`, keeps each table with the command that "
             "made it: a build from one work directory replaces the tables it makes and keeps the others.", ""]
    for i, c in enumerate(commands, 1):
        lines.append(f"{i}. `{c['command']}` (work directory `{c['out']}`), on {machine(c['machine'])}."
                     + ("" if c["command"] in made else " Its tables have all been made again since."))
    lines += ["",
              "Every generator was trained on its row's subset alone (the first observed transitions of the "
              "row's dataset, as many as `none` holds below) and applied to it by `ctdg-infer augment`; "
              "`oracle` adds the simulator's recorded ground truth of the same transitions. Learners were "
              "trained from seeds 0, 1, ... (each table gives the count) and evaluated on the same episodes "
              "(eval seed 10 000). "
              "`best` is the best evaluation episode of a run (the thesis' Table 5.3 metric), `final` the last "
              "evaluation's mean over its episodes; the intervals are 95% percentile bootstraps over seeds "
              "(stats.difference). An interval that holds 0 is within noise. A generated transition "
              "terminates where the model's cf_terminated says so (S-CTDG with its head, dynamics), else "
              "where its source does (WRe-CTDG; contract §1.4). A table's title names its generators' iterations "
              f"where they are not the thesis' (§5.4.3: WRe-CTDG {spaced(THESIS_ITERATIONS['wre-ctdg'])}, "
              f"S-CTDG {spaced(THESIS_ITERATIONS['s-ctdg'])} and the dynamics model S-CTDG's).", "",
              *cuts(commands, tables), "## Data per arm", "",
              "| row | arm | observed | generated | observed terminating | generated terminating |",
              "|---|---|---|---|---|---|"]
    tabled = {(t["made_by"], t["row"]) for t in tables}
    for c in commands:
        mark = f" ({number[c['command']]})" if number[c["command"]] > 1 else ""
        for d in (d for d in c["data"] if (c["command"], d["row"]) in tabled):
            lines.append(f"| {d['row']}{mark} | {d['arm']} | {d['observed']} | {d['generated']} | "
                         f"{d['observed_terminated']} | {d['generated_terminated']} |")
    lines += ["", "## Best policy per env", "",
              "The run with the highest final return per env; `ship` is its export, to be re-evaluated on "
              "fresh episodes before it replaces a shipped policy.", "",
              "| env | row | arm | learner | budget | seed | final | best | ship |", "|---|---|---|---|---|---|---|---|---|"]
    for r in best_runs(tables):
        lines.append(f"| {r['env']} | {r['row']} | {r['arm']} | {r['learner']} | x{r['budget']} | {r['seed']} | "
                     f"{r['final']:.4g} | {r['best']:.4g} | `python -m ctdg_train export --run "
                     f"{r['run']} --out {r['learner']}.onnx` |")
    searched = sum(1 for t in tables if t["top"])
    if searched < len(tables):
        lines += ["", f"Searched: {searched} of the {len(tables)} tables, those whose top run the record holds; the "
                  "others were spliced in before the report kept one."]
    summary = path.with_name(f"{path.stem}-summary.png")
    plot_summary(tables, summary)
    lines += ["", "## Summary", "", f"![every table's final return minus none's]({summary.name})", "",
              *discussion(path)]
    kept = notes(path)
    for t in tables:
        by = number[t["made_by"]]
        lines += ["", f"## {t['title']}", "", *([f"Made by command {by} above.", ""] if by > 1 else []),
                  *([*kept[t["title"]], ""] if t["title"] in kept else []),
                  *t["lines"], "", f"![{t['title']}]({t['figure']})"]
    write_atomically(path.with_suffix(".json"), json.dumps({"commands": commands, "tables": tables}, indent=1) + "\n")
    write_atomically(path, "\n".join(lines) + "\n")
