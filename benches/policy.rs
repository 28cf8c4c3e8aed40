//! One-observation latency of the shipped policies inside a controller: `Policy::act` on one
//! stacked state, on tract, for the D3QN (Acrobot) and the TD3 actor (HalfCheetah). The target
//! (issue "Policies"): p99 at most 20 µs, and at least 10x faster than onnxruntime-python's
//! per-call latency (`benches/eval_compare.py` measures that one).
//!
//! ```sh
//! cargo bench --bench policy
//! ```
use std::hint::black_box;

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
    }
    group.finish();
}

criterion_group! { name = benches; config = common::criterion(); targets = act }
criterion_main!(benches);
