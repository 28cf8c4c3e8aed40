//! Pure inference: one `CounterfactualModel::predict` call on the shipped S-CTDG model
//! (`models/acrobot/s-ctdg.onnx`, or `$CTDG_BENCH_MODEL`), per backend (tract and dense always,
//! ort-cpu when ONNX Runtime loads) and batch size (1, 64, 4096 rows). Throughput is in rows.
//!
//! ```sh
//! VIRTUAL_ENV=$PWD/.venv cargo bench --bench inference   # VIRTUAL_ENV: where ONNX Runtime is found
//! ```
use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, SamplingMode, Throughput};
use ctdg_infer::{
    backend::{BackendChoice, BackendOptions},
    model::{Batch, CounterfactualModel},
    onnx::ModelInfo,
};

mod common;

const BATCH_SIZES: [usize; 3] = [1, 64, 4096];

/// A batch of `rows` rows with varied states and every pair of discrete actions.
fn batch(model: &CounterfactualModel, rows: usize) -> Batch {
    let (n, d, a) = (model.spec.stack_len, model.frame_len(), model.spec.action_width());
    let mut batch = model.batch();
    for row in 0..rows {
        let value = |k: usize| ((row * 31 + k) as f32 * 0.37).sin();
        let state: Vec<f32> = (0..n * d).map(value).collect();
        let next: Vec<f32> = (0..d).map(|k| value(n * d + k)).collect();
        let (mut action, mut cf_action) = (vec![0.0; a], vec![0.0; a]);
        action[row % a] = 1.0;
        cf_action[(row + 1) % a] = 1.0;
        batch.push(&state, &next, &action, &cf_action);
    }
    batch
}

fn inference(c: &mut Criterion) {
    let info = ModelInfo::read(&common::model_path()).expect("the model loads");
    let spec = info.spec().expect("the model declares its contract");
    let mut group = c.benchmark_group("inference");
    for choice in [BackendChoice::Dense, BackendChoice::Tract, BackendChoice::OrtCpu] {
        // ort-cpu only where ONNX Runtime is found; say so when it is not.
        let mut model = match CounterfactualModel::open(info.clone(), spec.clone(), choice, &BackendOptions::default()) {
            Ok((model, reason)) => {
                eprintln!("backend: {reason}");
                model
            }
            Err(e) => {
                eprintln!("skipping {choice}: {e}");
                continue;
            }
        };
        for rows in BATCH_SIZES {
            let input = batch(&model, rows);
            // A large batch is a long call: one per sample is plenty.
            group.sampling_mode(if rows >= 1024 { SamplingMode::Flat } else { SamplingMode::Auto });
            group.throughput(Throughput::Elements(rows as u64));
            group.bench_with_input(BenchmarkId::new(choice.to_string(), rows), &input, |b, input| {
                b.iter(|| {
                    let out = model.predict(black_box(input)).expect("inference runs");
                    black_box(out.cf_reward[0]);
                })
            });
        }
    }
    group.finish();
}

criterion_group! { name = benches; config = common::criterion(); targets = inference }
criterion_main!(benches);
