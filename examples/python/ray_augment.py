"""Augment a folder of MCAP datasets as a Ray Data job (docs/ECOSYSTEM.md): one file per task, the
rows carry paths (every worker reads and writes the files itself, on storage all of them see), and
ctdg_infer does the work, one core per worker, each worker opening the model once.

    python examples/python/ray_augment.py MODEL.onnx IN_DIR OUT_DIR [--factor 4] [--seed 0] [--workers 2] [--backend auto]
    python examples/python/ray_augment.py ... --address auto   # on a running Ray cluster

File i of the sorted folder is augmented with seed SEED + i, whichever worker takes it: byte for byte
`ctdg-infer augment MODEL FILE --factor F --seed SEED+i --backend B` with the engine B the workers
opened (name it: a worker's `auto` chooses before it sees a file's size, the command line's after).
Prints one line per file, then the total, e.g. for two files of the shipped demo's shape:
    a.mcap -> OUT_DIR/a.augmented.mcap: 2000 observed + 6000 counterfactual transitions, seed 0
    b.mcap -> OUT_DIR/b.augmented.mcap: 2000 observed + 6000 counterfactual transitions, seed 1
    2 files: 4000 observed + 12000 counterfactual transitions
"""

import argparse
from pathlib import Path

import ray

import ctdg_infer


class Augmenter:
    """A worker (a Ray actor): opens the model once, then augments each file it is given."""

    def __init__(self, model: str, out_dir: str, factor: int, backend: str):
        self.model = ctdg_infer.Counterfactual(model, backend=backend, threads=1)  # one engine thread: one CPU per worker
        self.out_dir, self.factor = Path(out_dir), factor

    def __call__(self, row: dict) -> dict:
        """One task: the file `row` names, augmented into the output folder with its seed."""
        src = Path(row["path"])
        dst = self.out_dir / f"{src.stem}.augmented.mcap"
        done = ctdg_infer.augment(self.model, src, dst, factor=self.factor, seed=row["seed"])
        return {"path": src.name, "output": str(dst), "seed": row["seed"], "observed": done["observed"],
                "counterfactuals": done["counterfactuals"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("in_dir", type=Path)
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--factor", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2, help="files augmented at once, one CPU each")
    parser.add_argument("--backend", default="auto", help="the engine every worker opens (ctdg-infer augment's --backend)")
    parser.add_argument("--address", default=None, help="a Ray cluster's address; unset: a local instance")
    args = parser.parse_args()
    paths = sorted(args.in_dir.glob("*.mcap"))
    if not paths:
        parser.error(f"{args.in_dir} holds no .mcap files")
    args.out_dir.mkdir(parents=True, exist_ok=True)

    # 1. Start Ray: a local instance of --workers CPUs, or join the cluster at --address.
    ray.init(address=args.address, num_cpus=None if args.address else args.workers, include_dashboard=False)
    try:
        # 2. One row per file, {path, seed}, one block per row so that each file is its own task.
        rows = [{"path": str(p.resolve()), "seed": args.seed + i} for i, p in enumerate(paths)]
        files = ray.data.from_items(rows, override_num_blocks=len(rows))
        # 3. Map the files over a pool of --workers Augmenters, one CPU each, each its model loaded once.
        worker = {"model": str(Path(args.model).resolve()), "out_dir": str(args.out_dir.resolve()),
                  "factor": args.factor, "backend": args.backend}
        done = files.map(Augmenter, fn_constructor_kwargs=worker, concurrency=args.workers, num_cpus=1).take_all()
    finally:
        ray.shutdown()

    # 4. Report per file, in the folder's order, and the total.
    for row in sorted(done, key=lambda r: r["seed"]):
        print(f"{row['path']} -> {row['output']}: {row['observed']} observed + {row['counterfactuals']} "
              f"counterfactual transitions, seed {row['seed']}")
    print(f"{len(done)} files: {sum(r['observed'] for r in done)} observed + "
          f"{sum(r['counterfactuals'] for r in done)} counterfactual transitions")


if __name__ == "__main__":
    main()
