"""The study (issue 13): do counterfactuals make better offline policies?

Per row (an environment and its behaviour data), from one collected dataset: the first N
observed transitions (thesis §5.4.3: 10 000, Diabetes 20) are the subset every arm starts from.
Arms, what a policy trains on:
  none      the subset alone
  wre-ctdg  the subset plus `ctdg-infer augment` with a WRe-CTDG trained on the subset
  s-ctdg    the same with S-CTDG (with its cf_terminated head unless --no-terminated-head)
  oracle    the subset plus the simulator's recorded ground-truth counterfactuals (`subset --oracle`)
  dynamics  the same as wre-ctdg with the no-abduction forward model (dynamics.py)
Every generator is trained on the subset alone, so nothing outside it leaks into an arm, and all
augmentation goes through the `ctdg-infer` binary (factor 4, Diabetes 8). Each arm trains the
env's learners, the thesis' one (D3QN or TD3, §5.4.4) and the offline baseline (CQL or TD3+BC),
for each --seeds seed and each budget (multiples of the thesis' steps), all evaluated on the
same episodes (eval seed 10 000). The row `acrobot-mixed` collects with 30% of the actions from
the energy-pumping rule (collect --behaviour), where a random policy's data has nothing to learn.
The ablations (ROWS) vary the subset's size, the share of its transitions whose ground truth
S-CTDG sees (`subset --ground-truth-share`; augmentation still covers every transition), and the
observation noise.

Every stage is a subprocess with its log (suite.Runner): re-running resumes, skipping the stages
whose inputs (and program) have the digests stamped, so a changed flag, input or `ctdg-infer`
binary redoes the stages it reaches, and a rebuilt binary that writes the same augmented file
redoes none of the policies trained on it. The results (results.json) and, with --report, the
report are written from the runs' logs (stats.py, study_report.py).

    python -m ctdg_train study --out runs/study --report docs/STUDY.md
    python -m ctdg_train study --quick --out runs/study-quick --report runs/study-quick/STUDY.md   # minutes
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym

from . import dynamics, s_ctdg, wre_ctdg
from .checkpoint import write_atomically
from .cli import Failed, arg
from .collect import ENVS, make_env
from .dataset import read_dataset
from .offline import TRAINING_STEPS
from .stats import run_returns
from .suite import Runner, Stage


@dataclass(frozen=True)
class Row:
    """One table of the study: its data and the arms it compares."""

    env: str                          # collect's env name
    behaviour: str = "uniform"        # collect's --behaviour
    noise_std: float | None = None    # collect's --noise-std; unset: the thesis' 1
    subset: int | None = None         # observed transitions; unset: the thesis' (SUBSET)
    ground_truth: float = 1.0         # share of the subset's transitions whose ground truth S-CTDG sees
    arms: tuple[str, ...] | None = None  # unset: every arm of --arms
    ablation: bool = False            # its seeds are --ablation-seeds


ARMS = ("none", "wre-ctdg", "s-ctdg", "oracle", "dynamics")
# The main rows, then the ablations (on the mixed-behaviour Acrobot: on the uniform one no
# learner has anything to learn) and the noise comparison.
ROWS = {
    "acrobot": Row("acrobot"), "acrobot-mixed": Row("acrobot", "mixed:0.3"), "halfcheetah": Row("halfcheetah"),
    "ant": Row("ant"), "diabetes": Row("diabetes"),
    # data scarcity: generators trained on each subset only
    "acrobot-mixed-n1000": Row("acrobot", "mixed:0.3", subset=1_000, ablation=True),
    "acrobot-mixed-n3000": Row("acrobot", "mixed:0.3", subset=3_000, ablation=True),
    "diabetes-n10": Row("diabetes", subset=10, ablation=True),
    "diabetes-n50": Row("diabetes", subset=50, ablation=True),
    # S-CTDG's prerequisite: ground truth for a share of the transitions, augmentation of all (not
    # on Diabetes: 10% of its 20 transitions is one subject, too few for an episode-wise validation split)
    "acrobot-mixed-gt10": Row("acrobot", "mixed:0.3", ground_truth=0.1, arms=("none", "s-ctdg"), ablation=True),
    "acrobot-mixed-gt50": Row("acrobot", "mixed:0.3", ground_truth=0.5, arms=("none", "s-ctdg"), ablation=True),
    # the same comparison at a tenth of the thesis' observation noise
    "acrobot-mixed-std0.1": Row("acrobot", "mixed:0.3", noise_std=0.1, ablation=True),
}
GENERATORS = {"wre-ctdg": ("wre-ctdg", wre_ctdg.CHECKPOINT), "s-ctdg": ("train", s_ctdg.CHECKPOINT),
              "dynamics": ("dynamics", dynamics.CHECKPOINT)}  # arm: (subcommand, checkpoint)
THESIS_ITERATIONS = {"s-ctdg": 100_000, "wre-ctdg": 10_000}  # §5.4.3; the dynamics model takes S-CTDG's
LEARNERS = {"discrete": ("d3qn", "cql"), "box": ("td3", "td3bc")}
SUBSET, FACTOR = {"diabetes": 20}, {"diabetes": 8}  # thesis §5.4.3; other envs 10 000 and 4
# --quick: sizes that run the whole pipeline in minutes (3 Acrobot episodes: a validation split
# needs two), one seed, two arms.
QUICK = {"transitions": 1_200, "subset": 1_100, "s_ctdg_iterations": 40, "wre_iterations": 40,
         "dynamics_iterations": 40, "generator_eval_every": 20, "learner_steps": 20, "eval_every": 10,
         "eval_episodes": 2, "budgets": (1,)}


@dataclass
class Args:
    out: str = arg("runs/study", "work directory: datasets, generators, policies, logs and stamps")
    envs: tuple[str, ...] | None = arg(None, "rows; unset: all (with --quick: acrobot)", choices=sorted(ROWS))
    arms: tuple[str, ...] | None = arg(None, "arms; unset: all (with --quick: none and s-ctdg)", choices=ARMS)
    learners: tuple[str, ...] | None = arg(None, "learners, of those an env's actions take (LEARNERS); unset: "
                                                 "both", choices=sorted({l for ls in LEARNERS.values() for l in ls}))
    seeds: int | None = arg(None, "training seeds 0..S-1 of every learner; unset: 5 (with --quick: 1)")
    ablation_seeds: int | None = arg(None, "the same for the ablation rows (ROWS); unset: --seeds")
    budgets: tuple[int, ...] = arg((1, 10), "learner budgets, in multiples of the thesis' steps (§5.4.4)")
    ablation_budgets: tuple[int, ...] | None = arg(None, "the same for the ablation rows; unset: --budgets")
    max_steps: int | None = arg(None, "skip (and report as cut) a learner run of more steps than this: the "
                                      "compute cut that keeps every arm of a table", minimum=1)
    transitions: int | None = arg(None, "collected transitions per row; unset: the thesis' (§5.4.1)", minimum=1)
    subset: int | None = arg(None, "observed transitions every arm starts from; unset: 10 000, Diabetes 20 (§5.4.3)",
                             minimum=1)
    factor: int | None = arg(None, "augmentation factor; unset: 4, Diabetes 8 (§5.4.3)", minimum=1)
    s_ctdg_iterations: int = arg(THESIS_ITERATIONS["s-ctdg"], "S-CTDG steps (thesis §5.4.3)", minimum=1)
    wre_iterations: int = arg(THESIS_ITERATIONS["wre-ctdg"], "WRe-CTDG generator-encoder steps (thesis §5.4.3)",
                              minimum=1)
    dynamics_iterations: int | None = arg(None, "dynamics-model steps; unset: S-CTDG's", minimum=1)
    generator_eval_every: int | None = arg(None, "generator steps between validation passes; unset: each one's default",
                                           minimum=1)
    terminated_head: bool = arg(True, "S-CTDG learns cf_terminated from its ground truth")
    learner_steps: int | None = arg(None, "a learner's steps at budget 1; unset: the thesis' for the env", minimum=1)
    eval_every: int | None = arg(None, "learner steps between evaluations; unset: a tenth of the steps", minimum=1)
    eval_episodes: int | None = arg(None, "episodes per evaluation; unset: the learners' (10, Diabetes 1 000)",
                                    minimum=1)
    quick: bool = arg(False, "tiny sizes, one seed, two arms (see QUICK; a flag set to other than its default "
                             "still counts): the whole pipeline in minutes")
    seed: int = arg(0, "seed of the collected data, the generators and the augmentation")
    ctdg_infer: str | None = arg(None, "the ctdg-infer binary; unset: $CTDG_INFER, else ctdg-infer on PATH")
    jobs: int = arg(2, "stages run side by side", minimum=1)
    threads: int = arg(1, "torch CPU threads per stage", minimum=1)
    report: str | None = arg(None, "write the report (Markdown) here, its figures and record (.json) beside it; "
                                   "the tables of an earlier report there that this run does not make are kept")


def settle(args: Args) -> Args:
    """--quick's sizes where a flag was left at its default, and the unset choices filled in."""
    if args.quick:
        defaults = {f.name: f.default for f in dataclasses.fields(Args)}
        args = Args(**{**args.__dict__, **{k: v for k, v in QUICK.items() if getattr(args, k) == defaults[k]}})
    args = Args(**{**args.__dict__,
                   "envs": args.envs or (("acrobot",) if args.quick else tuple(ROWS)),
                   "arms": args.arms or (("none", "s-ctdg") if args.quick else ARMS),
                   "seeds": args.seeds or (1 if args.quick else 5)})
    for row in args.envs:
        if not learners(args, ROWS[row].env):
            raise ValueError(f"--learners {' '.join(args.learners)}: none of them trains on {row}'s actions")
    return args


def ctdg_infer(args: Args) -> str:
    path = args.ctdg_infer or os.environ.get("CTDG_INFER") or shutil.which("ctdg-infer")
    if not path or not Path(path).exists():
        raise FileNotFoundError("no ctdg-infer binary: pass --ctdg-infer, set CTDG_INFER, or put it on PATH")
    return str(Path(path).resolve())


@functools.cache
def action_kind(env: str) -> str:
    """"discrete" or "box", read from the env's own action space (so an env added to collect's
    ENVS needs no entry here)."""
    made = make_env(ENVS[env].id)
    try:
        return "discrete" if isinstance(made.action_space, gym.spaces.Discrete) else "box"
    finally:
        made.close()


def learners(args: Args, env: str) -> list[str]:
    """The learners an env's policies train with: those of its action space, less any --learners
    leaves out."""
    return [l for l in LEARNERS[action_kind(env)] if args.learners is None or l in args.learners]


def steps(args: Args, env: str, budget: int) -> int:
    base = args.learner_steps if args.learner_steps is not None else TRAINING_STEPS[ENVS[env].id]
    return base * budget


def arm_data(out: Path, row: str, arm: str) -> Path:
    """The file an arm's policies train on."""
    return out / row / {"none": "subset.mcap", "oracle": "oracle.mcap"}.get(arm, f"{arm}/augmented.mcap")


def policy_run(out: Path, row: str, arm: str, learner: str, budget: int, seed: int) -> Path:
    return out / row / "policies" / arm / f"{learner}-x{budget}" / f"seed-{seed}"


def row_budgets(args: Args, row: str) -> tuple[int, ...]:
    return args.ablation_budgets if ROWS[row].ablation and args.ablation_budgets else args.budgets


def budgets(args: Args, row: str) -> list[int]:
    """The budgets a row's learners run at: --budgets (or --ablation-budgets) less those
    --max-steps cuts."""
    env = ROWS[row].env
    return [b for b in row_budgets(args, row) if args.max_steps is None or steps(args, env, b) <= args.max_steps]


def seeds(args: Args, row: str) -> int:
    return args.ablation_seeds if ROWS[row].ablation and args.ablation_seeds else args.seeds


def row_arms(args: Args, row: str) -> list[str]:
    return [a for a in args.arms if ROWS[row].arms is None or a in ROWS[row].arms]


def data_stages(args: Args, row: str, out: Path) -> list[Stage]:
    r, d = ROWS[row], out / row
    collect = ["collect", "--env", r.env, "--seed", str(args.seed), "--out", str(d / "train.mcap")]
    collect += ["--behaviour", r.behaviour] if r.behaviour != "uniform" else []
    collect += ["--noise-std", str(r.noise_std)] if r.noise_std is not None else []
    collect += ["--transitions", str(args.transitions)] if args.transitions else []
    n = str(args.subset or r.subset or SUBSET.get(r.env, 10_000))
    share = ["--ground-truth-share", str(r.ground_truth), "--seed", str(args.seed)] if r.ground_truth < 1 else []
    stages = [Stage(f"{row}-collect", collect, outputs=[d / "train.mcap"]),
              Stage(f"{row}-subset", ["subset", "--data", str(d / "train.mcap"), "--transitions", n, *share,
                                      "--out", str(d / "subset.mcap")],
                    inputs=[d / "train.mcap"], outputs=[d / "subset.mcap"])]
    if "oracle" in row_arms(args, row):
        stages.append(Stage(f"{row}-oracle", ["subset", "--data", str(d / "train.mcap"), "--transitions", n,
                                              "--oracle", "--out", str(d / "oracle.mcap")],
                            inputs=[d / "train.mcap"], outputs=[d / "oracle.mcap"]))
    return stages


def generator_iterations(args: Args) -> dict[str, int]:
    """Each generator arm's training iterations; the dynamics model's default is S-CTDG's, as its size is."""
    return {"wre-ctdg": args.wre_iterations, "s-ctdg": args.s_ctdg_iterations,
            "dynamics": args.dynamics_iterations or args.s_ctdg_iterations}


def generator_stages(args: Args, row: str, arm: str, out: Path, program: str) -> list[Stage]:
    """Train on the subset, export, augment the subset through ctdg-infer."""
    command, ckpt = GENERATORS[arm]
    subset, run = out / row / "subset.mcap", out / row / arm
    iterations = generator_iterations(args)[arm]
    train = [command, "--data", str(subset), "--out", str(run), "--seed", str(args.seed),
             "--iterations", str(iterations), "--threads", str(args.threads)]
    train += ["--eval-every", str(args.generator_eval_every)] if args.generator_eval_every else []
    train += ["--terminated-head"] if arm == "s-ctdg" and args.terminated_head else []
    model = run / f"{arm}.onnx"
    factor = str(args.factor or FACTOR.get(ROWS[row].env, 4))
    return [Stage(f"{row}-{arm}-train", train, inputs=[subset], outputs=[run / ckpt]),
            Stage(f"{row}-{arm}-export", ["export", "--run", str(run), "--out", str(model)],
                  inputs=[run / ckpt], outputs=[model]),
            Stage(f"{row}-{arm}-augment", ["augment", str(model), str(subset), "-o", str(run / "augmented.mcap"),
                                           "--factor", factor, "--seed", str(args.seed), "--backend", "tract"],
                  inputs=[model, subset], outputs=[run / "augmented.mcap"], program=program)]


def policy_stages(args: Args, row: str, out: Path) -> list[Stage]:
    """A row's learner runs a table (learner, budget) at a time, and within a table seed by seed
    over every arm, so that a study stopped part way leaves whole tables, or tables whose arms
    have the same seeds, never an arm missing from one."""
    env, stages = ROWS[row].env, []
    evaluation = (["--eval-every", str(args.eval_every)] if args.eval_every else []) + \
                 (["--eval-episodes", str(args.eval_episodes)] if args.eval_episodes else [])
    for learner in learners(args, env):
        for budget in budgets(args, row):
            table = ["--steps", str(steps(args, env, budget)), "--threads", str(args.threads), *evaluation]
            for seed in range(seeds(args, row)):
                for arm in row_arms(args, row):
                    data, run = arm_data(out, row, arm), policy_run(out, row, arm, learner, budget, seed)
                    argv = [learner, "--data", str(data), "--out", str(run), "--seed", str(seed), *table]
                    stages.append(Stage(f"{row}-{arm}-{learner}-x{budget}-s{seed}", argv, inputs=[data],
                                        outputs=[run / f"{learner}.pt", run / "log.csv"]))
    return stages


def main(args: Args) -> None:
    args = settle(args)
    out = Path(args.out)
    runner = Runner(out, args.threads, tag="study")
    for row in args.envs:
        (out / row).mkdir(parents=True, exist_ok=True)
    program = ctdg_infer(args) if set(args.arms) & set(GENERATORS) else None

    def chain(stages: list[Stage]) -> None:
        for stage in stages:
            runner.run(stage)

    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        for f in [pool.submit(chain, data_stages(args, row, out)) for row in args.envs]:
            f.result()
        for f in [pool.submit(chain, generator_stages(args, row, arm, out, program))
                  for row in args.envs for arm in row_arms(args, row) if arm in GENERATORS]:
            f.result()
        policies = [s for row in args.envs for s in policy_stages(args, row, out)]
        finished = itertools.count(1)

        def counted(stage: Stage) -> None:
            runner.run(stage)
            runner.say(f"{next(finished)} of {len(policies)} policy runs finished")

        for f in [pool.submit(counted, s) for s in policies]:
            f.result()

    results = collect_results(args, out)
    write_atomically(out / "results.json", json.dumps(results, indent=2) + "\n")
    print(f"[study] results: {out / 'results.json'}")
    if args.report:
        from .study_report import write_report  # matplotlib only here

        write_report(results, out, Path(args.report))
        print(f"[study] report: {args.report}")


def collect_results(args: Args, out: Path) -> dict:
    """Per policy run its returns (stats.run_returns) and per arm what its data holds; with the
    command and the settings, everything the report is built from."""
    runs, data, cut = [], [], []
    for row in args.envs:
        env = ROWS[row].env
        cut += [{"row": row, "budget": b, "steps": steps(args, env, b)}
                for b in row_budgets(args, row) if b not in budgets(args, row)]
        for arm in row_arms(args, row):
            ds = read_dataset(arm_data(out, row, arm))
            data.append({"row": row, "arm": arm, "observed": len(ds), "generated": len(ds.generated),
                         "observed_terminated": int(ds.terminated.sum()),
                         "generated_terminated": int(ds.generated.terminated.sum())})
            for learner in learners(args, env):
                for budget in budgets(args, row):
                    for seed in range(seeds(args, row)):
                        run = policy_run(out, row, arm, learner, budget, seed)
                        runs.append({"row": row, "env": ENVS[env].id, "arm": arm, "learner": learner,
                                     "budget": budget, "steps": steps(args, env, budget), "seed": seed,
                                     "log": str(run / "log.csv"), **run_returns(run / "log.csv"),
                                     **(diabetes_figures(run, learner) if env == "diabetes" else {})})
    import platform

    import torch

    machine = {"platform": platform.platform(), "cpus": os.cpu_count(), "cpu": cpu_name(), "torch": torch.__version__}
    # where they differ from the thesis', the generators' iterations name the tables: tables whose
    # generators trained for other budgets are other tables
    generators = generator_iterations(args)
    return {"command": command_line(args), "machine": machine, "data": data, "runs": runs, "cut": cut,
            "generators": None if generators == generator_iterations(Args()) else generators,
            "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in args.__dict__.items()}}


def cpu_name() -> str:
    """The CPU by /proc/cpuinfo's model name, family and model (one name covers several
    generations: "AMD EPYC" is Zen 3 at family 25 model 1, Zen 5 at 26/2), and its widest vector
    unit, since the runs' times depend on them; empty where there is no /proc/cpuinfo."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""
    field = lambda name: next((line.split(":", 1)[1].strip() for line in text.splitlines()
                               if line.split(":", 1)[0].strip() == name), "?")
    vector = "AVX-512" if " avx512f" in text else "AVX2" if " avx2" in text else "no AVX2"
    return f"{field('model name')}, family {field('cpu family')} model {field('model')}, {vector}"


def diabetes_figures(run: Path, learner: str) -> dict[str, float]:
    """What Diabetes' heavy-tailed return 1/Y hides (Y, log HbA1c, is near 0 or negative for a
    few subjects): the final policy's mean Y and median return on its final evaluation's
    subjects, and the share of its decisions that treat, the optimal policy's choice at both
    visits (Eq. 4.5: E[Y] is lowest, 1.05, when a0 = a1 = 1)."""
    import numpy as np
    import torch

    from .export import POLICIES
    from .offline import episode_returns

    q, ckpt = POLICIES[learner].load_checkpoint(run)
    actions = []

    @torch.no_grad()
    def greedy(states):
        actions.append(q(torch.from_numpy(states)).argmax(1).numpy())
        return actions[-1]

    returns = episode_returns(greedy, ckpt["dataset_metadata"], ckpt["eval"]["episodes"], ckpt["args"]["eval_seed"])
    if not np.isclose(returns.mean(), ckpt["eval"]["mean"], rtol=1e-9, atol=0):
        raise Failed(f"{run}: its final policy returns {returns.mean()} where its log has {ckpt['eval']['mean']}")
    # a Diabetes episode's return is its one reward, 1 / Y
    return {"mean_y": float((1 / returns).mean()), "median_return": float(np.median(returns)),
            "treats": float(np.concatenate(actions).mean())}


def command_line(args: Args) -> str:
    """The command that redoes this study, every setting spelled out (--quick's included)."""
    words = ["python", "-m", "ctdg_train", "study"]
    for f in dataclasses.fields(Args):
        value, flag = getattr(args, f.name), "--" + f.name.replace("_", "-")
        if f.name == "quick" or value is None:
            continue
        if isinstance(value, bool):
            words.append(flag if value else "--no-" + flag[2:])
        else:
            words += [flag, *map(str, value if isinstance(value, tuple) else (value,))]
    return " ".join(words)
