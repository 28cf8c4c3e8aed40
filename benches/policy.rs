//! One-observation latency of the shipped policies inside a controller: `Policy::act` on one
//! stacked state, on tract, for the D3QN (Acrobot) and the TD3 actor (HalfCheetah). The target
//! (issue "Policies"): p99 at most 20 µs, and at least 10x faster than onnxruntime-python's
//! per-call latency (`benches/eval_compare.py` measures that one). After criterion's mean, each
//! policy prints the percentiles of 200 000 timed calls.
//!
//! ```sh
//! cargo bench --bench policy
//! ```
use std::{
    hint::black_box,
    time::{Duration, Instant},
};

use criterion::{criterion_group, criterion_main, Criterion};
use ctdg_infer::policy::Policy;

mod common;

fn act(c: &mut Criterion) {
    let mut group = c.benchmark_group("policy_act");
    for (name, relative) in [("d3qn-acrobot", "models/acrobot/d3qn.onnx"), ("td3-halfcheetah", "models/halfcheetah/td3.onnx")] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(relative);
        let mut policy = match Policy::load(&path) {
            Ok(policy) => policy,
            Err(e) => {
                eprintln!("skipping {name}: {e}");
                continue;
            }
        };
        // A fixed, varied state [N_S * D].
        let state: Vec<f32> = (0..policy.state_len()).map(|k| (k as f32 * 0.37).sin()).collect();
        group.bench_function(name, |b| {
            b.iter(|| {
                policy.act(black_box(&state)).expect("the policy runs");
            })
        });
        percentiles(name, &mut policy, &state);
    }
    group.finish();
}

/// Criterion reports means; the target is on the tail. Times 200 000 single calls one by one
/// (`Instant` costs about 20 ns of each) and prints their p50, p90, p99 and p99.9.
fn percentiles(name: &str, policy: &mut Policy, state: &[f32]) {
    const CALLS: usize = 200_000;
    let mut took: Vec<Duration> = Vec::with_capacity(CALLS);
    for _ in 0..CALLS {
        let started = Instant::now();
        policy.act(black_box(state)).expect("the policy runs");
        took.push(started.elapsed());
    }
    took.sort_unstable();
    let at = |q: f64| took[((CALLS as f64 * q) as usize).min(CALLS - 1)].as_secs_f64() * 1e6;
    println!(
        "{name}: {CALLS} calls, p50 {:.1} µs, p90 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs",
        at(0.5),
        at(0.9),
        at(0.99),
        at(0.999)
    );
}

criterion_group! { name = benches; config = common::criterion(); targets = act }
criterion_main!(benches);
