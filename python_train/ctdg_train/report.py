"""The suite's report: RESULTS.md with the MAE table beside thesis Table 5.2, and one PNG of
training curves per (env, framework), drawn from each run's log.csv. Imported lazily by
suite.py: matplotlib (figures.py) is needed only here."""

from __future__ import annotations

from pathlib import Path

from .checkpoint import read_log, write_atomically
from .figures import plt, save_figure
from .suite import COLLECT_ENV_FLAGS, S_CTDG_ENV_FLAGS, runs, s_ctdg_settings

IMAGE_SECTION = "## Image states"  # from here on RESULTS.md is not the suite's (see write_report)

# log.csv columns drawn per framework: (panel title, columns)
PANELS = {
    "s-ctdg": [("loss (Eq. 4.10)", ["train_loss"]),
               ("validation MAE, state", ["val_mae_state", "copy_mae_state"]),
               ("validation MAE, reward", ["val_mae_reward", "copy_mae_reward"])],
    "wre-ctdg": [("critic: W estimate and L_C (Eq. 4.7, 4.9)", ["w", "critic_loss", "gradient_penalty"]),
                 ("generator-encoder: L_G,E (Eq. 4.8) and its terms", ["gen_loss", "reward_mse", "consistency_mse"]),
                 ("validation MAE, state", ["val_mae_state", "copy_mae_state"]),
                 ("validation MAE, reward", ["val_mae_reward", "copy_mae_reward", "val_factual_mae_reward"])],
}


def plot_run(logs: list[dict[str, list[float]]], framework: str, title: str, path: Path) -> None:
    """One panel per PANELS entry; an ensemble's members are drawn over each other, labelled by seed offset."""
    panels = PANELS[framework]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), constrained_layout=True)
    for ax, (name, columns) in zip(axes, panels):
        for i, log in enumerate(logs):
            for c in columns:
                ax.plot(log["iteration"], log[c], label=c + (f" (member {i})" if len(logs) > 1 else ""),
                        linestyle="--" if c.startswith("copy") else "-")
        if "MAE" in name and all(v > 0 for log in logs for c in columns for v in log[c]):
            ax.set_yscale("log")  # a zero (Acrobot's copied reward is exact) keeps it linear
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("iteration")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)


def departures(args) -> str:
    """The per-environment settings the suite added (suite.py's tables), as a clause."""
    if not args.env_flags:
        return ""
    envs = sorted(COLLECT_ENV_FLAGS.keys() | S_CTDG_ENV_FLAGS.keys())
    clauses = []
    for env in envs:
        iterations, flags, members = s_ctdg_settings(args, env)
        seeds = ", ".join(str(args.seed + i) for i in range(members))
        ensemble = f", the median of {members} generators from seeds {seeds}" if members > 1 else ""
        clauses.append(f"{env} (collect `{' '.join(COLLECT_ENV_FLAGS.get(env, []))}`, S-CTDG `{' '.join(flags)}`"
                       f" for at most {iterations} iterations{ensemble})")
    return "; except on " + ", ".join(clauses) + "; suite.py says why"


def write_report(args, out: Path, results: list[dict], report: Path) -> None:
    figures = report / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Training suite results",
        "",
        "Written by `python -m ctdg_train suite` (`python_train/ctdg_train/suite.py`); every figure",
        "below comes from that run. MAE is scored by `python -m ctdg_train validate` on a test dataset",
        f"from seed {args.test_seed} ({args.test_transitions} transitions per env), which no model saw while",
        "training; copy-the-factual predicts s'_{t+1} = S_{t+1} and r'_{t+1} = r_{t+1}.",
        "",
        "Settings of this run, beside the thesis' (§5.4.1, §5.4.3):",
        "",
        f"- training transitions: {args.transitions or 'the thesis’ per env (20 000, 50 000, 50 000, 100)'}",
        f"- S-CTDG: {args.s_ctdg_iterations} iterations (thesis 100 000), validation every "
        f"{args.s_ctdg_eval_every}, "
        + (f"early stop after {args.s_ctdg_patience} passes without improvement; " if args.s_ctdg_patience
           else "no early stop; ")
        + "the checkpoint kept is the best on the validation episodes of the training seed "
          "(an ensemble member's: its own seed)",
        f"- WRe-CTDG: {args.wre_iterations} iterations (thesis 10 000), the last checkpoint kept "
        "(choosing on ground truth would hand it the supervision it does without)",
        "- batch 32, Adam lr 1e-4, betas (0.5, 0.9) for both, as the thesis" + departures(args),
        "",
        "Thesis Table 5.2 is beside ours for reference, not as a like-for-like comparison: its S-CTDG",
        "robotic rows compare rendered images and its WRe-CTDG rows autoencoder codes, while ours compare",
        "numeric states; only its Diabetes row measures what ours does.",
        "",
        "| env | framework | pairs | MAE state | copy | copy / model | MAE reward | copy | thesis state | thesis reward | iteration kept / run | train s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        t_state, t_reward = r["thesis_mae"]
        secs = "" if r["train_seconds"] is None else f"{r['train_seconds']:.0f}"
        lines.append(
            f"| {r['env']} | {r['framework']} | {r['pairs']} | {r['mae_state']:.5f} | {r['copy_mae_state']:.5f} | "
            f"{r['copy_mae_state'] / r['mae_state']:.2f}x | {r['mae_reward']:.5f} | {r['copy_mae_reward']:.5f} | "
            f"{t_state:.5f} | {t_reward:.5f} | {', '.join(map(str, r['iteration']))} / {r['iterations']} | {secs} |")
    if any(r["members"] > 1 for r in results):
        lines += ["", "An ensemble's row lists each member's kept iteration, and its training seconds are the "
                  "members' summed (they train side by side)."]
    lines += ["", "Against the bars of the training-suite issue (state MAE on the test set):", ""]
    for r in results:
        ratio = r["copy_mae_state"] / r["mae_state"]
        bar = 3.0 if r["framework"] == "s-ctdg" and r["env"] != "diabetes" else 1.0
        verdict = "meets" if ratio > bar else "misses"
        lines.append(f"- {r['env']} {r['framework']}: {ratio:.2f}x better than copy-the-factual, "
                     f"{verdict} the bar of {'at least 3x' if bar > 1 else 'beating it'}")
    lines += ["", "Reward MAE is not comparable with copy's in the same way: the model is not given the factual",
              "reward (contract §2.1 inputs), while copying it is exact wherever the action does not change",
              "the reward.", "", "## Training curves", ""]
    for r in results:
        name = f"{r['env']}-{r['framework']}.png"
        logs = [read_log(run / "log.csv") for run in runs(args, r["env"], r["framework"], out)]
        plot_run(logs, r["framework"], f"{r['framework']} on {r['env']}", figures / name)
        lines += [f"![{r['framework']} on {r['env']}](figures/{name})", ""]
    # The image-state results are made by other commands (they say which); a rebuild keeps them.
    previous = (report / "RESULTS.md").read_text() if (report / "RESULTS.md").exists() else ""
    kept = previous[previous.find(IMAGE_SECTION):] if IMAGE_SECTION in previous else ""
    write_atomically(report / "RESULTS.md", "\n".join(lines) + ("\n" + kept if kept else ""))
