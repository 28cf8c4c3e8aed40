"""Policies, side by side with the Python way: one script, one machine, one go.

1. Evaluation throughput on Acrobot: a Gymnasium `Acrobot-v1` loop that calls
   onnxruntime-python once per step on the shipped D3QN (the observation noise and frame stack
   of its metadata applied, as `ctdg-infer eval` does), against `ctdg-infer eval --parallel N`.
   Environment steps per second for each, and the ratio (target: at least 20x).
2. One-observation latency: onnxruntime-python's `session.run` on one stacked state (median
   and p99 per call); `cargo bench --bench policy` gives the Rust figure (target: at least 10x
   faster, and p99 at most 20 us).

    .venv/bin/python benches/eval_compare.py [--policy models/acrobot/cql.onnx] [--episodes 20]
"""

import argparse
import json
import os
import pathlib
import platform
import subprocess
import time

import gymnasium as gym
import numpy as np
import onnxruntime as ort

REPO = pathlib.Path(__file__).resolve().parents[1]


def python_loop(policy: str, episodes: int, seed: int) -> tuple[float, int, float]:
    """Gymnasium + onnxruntime per step, as a user would write it: (seconds, steps, mean return)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1  # one observation per call: threads only add overhead
    session = ort.InferenceSession(policy, options, providers=["CPUExecutionProvider"])
    meta = session.get_modelmeta().custom_metadata_map
    stack_len, dim = int(meta["ctdg.stack_len"]), int(meta["ctdg.state_dim"])
    noise = meta["ctdg.noise"]  # `none` or `observation:normal:MEAN:STD`
    mean, std = map(float, noise.split(":")[2:4]) if noise.startswith("observation:normal:") else (0.0, 0.0)
    rng = np.random.default_rng(seed)
    env = gym.make("Acrobot-v1")
    steps, returns = 0, []
    started = time.perf_counter()
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        frame = (obs + rng.normal(mean, std, dim)).astype(np.float32) if std else obs.astype(np.float32)
        stack = [frame] * stack_len
        done, ret = False, 0.0
        while not done:
            state = np.stack(stack)[None]  # [1, N_S, D]
            action = int(session.run(["action"], {"state": state})[0][0])
            obs, reward, terminated, truncated, _ = env.step(action)
            frame = (obs + rng.normal(mean, std, dim)).astype(np.float32) if std else obs.astype(np.float32)
            stack = stack[1:] + [frame]
            ret += reward
            steps += 1
            done = terminated or truncated
        returns.append(ret)
    return time.perf_counter() - started, steps, float(np.mean(returns))


def per_call_latency(policy: str, calls: int = 5000) -> tuple[float, float]:
    """onnxruntime-python, one stacked state per call: (median, p99) in microseconds."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(policy, options, providers=["CPUExecutionProvider"])
    meta = session.get_modelmeta().custom_metadata_map
    state = np.random.default_rng(0).normal(size=(1, int(meta["ctdg.stack_len"]), int(meta["ctdg.state_dim"]))).astype(np.float32)
    output = session.get_outputs()[0].name
    for _ in range(200):
        session.run([output], {"state": state})
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        session.run([output], {"state": state})
        times.append(time.perf_counter() - t)
    times = np.array(times) * 1e6
    return float(np.median(times)), float(np.percentile(times, 99))


def rust_eval(binary: str, policy: str, episodes: int, parallel: int, seed: int) -> dict:
    run = subprocess.run([binary, "eval", policy, "--episodes", str(episodes), "--parallel", str(parallel),
                          "--seed", str(seed), "--json"], capture_output=True, text=True, check=True)
    return json.loads(run.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", default=str(REPO / "models/acrobot/cql.onnx"))
    parser.add_argument("--ctdg-infer", default=str(pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "release/ctdg-infer"))
    parser.add_argument("--episodes", type=int, default=20, help="episodes of the Python loop (Rust runs 50x as many)")
    parser.add_argument("--parallel", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    # 1. Evaluation throughput.
    seconds, steps, py_return = python_loop(args.policy, args.episodes, args.seed)
    py_rate = steps / seconds
    rust = rust_eval(args.ctdg_infer, args.policy, args.episodes * 50, args.parallel, args.seed)
    # 2. Per-call latency.
    median, p99 = per_call_latency(args.policy)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print("| evaluation of " + pathlib.Path(args.policy).name + " on Acrobot | episodes | env steps/s | mean return |")
    print("|---|---|---|---|")
    print(f"| Gymnasium + onnxruntime-python, one call per step | {args.episodes} | {py_rate:,.0f} | {py_return:.1f} |")
    print(f"| `ctdg-infer eval --parallel {args.parallel}` | {rust['episodes']} | {rust['steps_per_second']:,.0f} | {rust['mean']:.1f} |")
    print(f"| ratio | | {rust['steps_per_second'] / py_rate:.1f}x (target >= 20x) | |")
    print()
    print(f"onnxruntime-python one-observation latency: median {median:.1f} us, p99 {p99:.1f} us per call "
          "(compare with `cargo bench --bench policy`)")


if __name__ == "__main__":
    main()
