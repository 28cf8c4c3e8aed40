//! One-observation latency of the shipped policies as a controller calls them: `Policy::act` on
//! one stacked state (the golden file's dataset states in turn), for the CQL-trained D3QN network
//! (Acrobot) and the TD3 actor (HalfCheetah), as `Policy::load` runs it (the dense engine) and on
//! tract's plan (`Policy::load_with`), call after call with warm caches (a controller that does
//! other work between calls meets colder ones: examples/controller.rs measures `act` at 200 Hz,
//! its environment stepped and the thread asleep between ticks). The target
//! (issue "Policies"): p99 at most 20 µs, and at least 10x faster than onnxruntime-python's
//! per-call latency (`benches/eval_compare.py` measures that one). After criterion's mean, each
//! policy prints the percentiles of 200 000 timed calls, and those of a control: a loop of pure
//! arithmetic as long as the policy's median, whose tail is the machine's own (interrupts, the
//! hypervisor), since it touches no memory and allocates nothing.
//!
//! ```sh
//! cargo bench --bench policy
//! ```
use std::{
    hint::black_box,
    time::{Duration, Instant},
};

use criterion::{criterion_group, criterion_main, Criterion};
use ctdg_infer::{
    backend::{BackendChoice, BackendOptions},
    policy::Policy,
};

mod common;

fn act(c: &mut Criterion) {
    let mut group = c.benchmark_group("policy_act");
    let models = [("cql-acrobot", "models/acrobot/cql.onnx"), ("td3-halfcheetah", "models/halfcheetah/td3.onnx")];
    let tract = BackendOptions { threads: Some(1), ..Default::default() };
    for ((model, relative), engine) in models.iter().flat_map(|m| [(m, "dense"), (m, "tract")]) {
        let name = format!("{model}/{engine}");
        let path = common::repo(relative);
        let loaded = match engine {
            "dense" => Policy::load(&path),
            _ => Policy::load_with(&path, BackendChoice::Tract, &tract),
        };
        let mut policy = match loaded {
            Ok(policy) => policy,
            Err(e) => {
                eprintln!("skipping {name}: {e}");
                continue;
            }
        };
        // Real states [N_S * D]: the golden file's rows, taken from the policy's dataset. Which
        // inputs a ReLU zeroes, and so how many weight rows the dense engine reads, depends on them.
        // Each call takes the next row.
        let states = golden_states(&path.with_extension("golden.json"));
        let mut rows = states.chunks_exact(policy.state_len()).cycle();
        assert_eq!(policy.engine().0, engine, "{}", policy.engine().1);
        group.bench_function(&name, |b| {
            b.iter(|| {
                policy.act(black_box(rows.next().expect("cycled"))).expect("the policy runs");
            })
        });
        let median = percentiles(&name, || {
            policy.act(black_box(rows.next().expect("cycled"))).expect("the policy runs");
        });
        control(&name, median);
    }
    group.finish();
}

/// The `state` rows of a golden file, end to end.
fn golden_states(path: &std::path::Path) -> Vec<f32> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let golden: serde_json::Value = serde_json::from_str(&text).expect("a golden file is JSON");
    serde_json::from_value(golden["inputs"]["state"]["data"].clone()).expect("golden states are floats")
}

/// Criterion reports means; the target is on the tail. Times 200 000 single calls one by one
/// (`Instant`'s own cost is in each), prints their p50, p90, p99 and p99.9, and returns p50.
fn percentiles(name: &str, mut call: impl FnMut()) -> Duration {
    const CALLS: usize = 200_000;
    // Written before the loop (a value of nonzero bits, so not lazily zeroed pages), so that no
    // timed call shares its time with a page fault of this buffer.
    let mut took = vec![Duration::MAX; CALLS];
    for t in took.iter_mut() {
        let started = Instant::now();
        call();
        *t = started.elapsed();
    }
    took.sort_unstable();
    let at = |q: f64| took[((CALLS as f64 * q) as usize).min(CALLS - 1)];
    let us = |q: f64| at(q).as_secs_f64() * 1e6;
    println!(
        "{name}: {CALLS} calls, p50 {:.1} µs, p90 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs",
        us(0.5),
        us(0.9),
        us(0.99),
        us(0.999)
    );
    at(0.5)
}

/// The percentiles of a dependent chain of integer multiply-adds sized to last `median`: what
/// the machine alone adds to a call of that length.
fn control(name: &str, median: Duration) {
    let spin = |n: u64| (0..n).fold(1u64, |x, i| black_box(x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(i)));
    let probe = 100_000;
    let fastest = (0..5)
        .map(|_| {
            let started = Instant::now();
            black_box(spin(black_box(probe)));
            started.elapsed()
        })
        .min()
        .expect("five probes");
    let n = (probe as f64 * median.as_secs_f64() / fastest.as_secs_f64()) as u64;
    percentiles(&format!("{name} control"), || {
        black_box(spin(black_box(n)));
    });
}

criterion_group! { name = benches; config = common::criterion(); targets = act }
criterion_main!(benches);
