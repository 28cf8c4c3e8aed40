//! End to end: `augment` of the shipped demo (`models/acrobot/demo.mcap`, or
//! `$CTDG_BENCH_DATA`) with the shipped S-CTDG model (`models/acrobot/s-ctdg.onnx`, or
//! `$CTDG_BENCH_MODEL`) on tract, factor 4, into a temporary directory: read, batch, infer,
//! encode, write and commit. Throughput is in transitions written (observed + counterfactual),
//! as in the `augment` summary line.
//!
//! `augment/images`: the image demo (`models/acrobot/demo-images.mcap`, 64 x 64 frames) with
//! both shipped image models, on tract and, where the library is found, ONNX Runtime's CPU
//! provider: PNG decoding, stacks from the frame cache, the conv graph, PNG encoding.
//!
//! ```sh
//! cargo bench --bench augment
//! ```
use criterion::{criterion_group, criterion_main, Criterion, SamplingMode, Throughput};
use ctdg_infer::{
    augment::{augment, AugmentOptions},
    backend::{BackendChoice, BackendOptions},
    dataset::Dataset,
    model::CounterfactualModel,
    onnx::ModelInfo,
};

mod common;

const FACTOR: u32 = 4;

fn end_to_end(c: &mut Criterion) {
    let dataset = Dataset::open(&common::data_path()).expect("the dataset is valid");
    let info = ModelInfo::read(&common::model_path()).expect("the model loads");
    let spec = info.spec().expect("the model declares its contract");
    let dir = tempfile::tempdir().expect("a temporary directory");
    let options = AugmentOptions { factor: FACTOR, ..AugmentOptions::new(dir.path().join("augmented.mcap")) };

    let mut group = c.benchmark_group("augment");
    // A run is a whole job: one run per sample.
    group.sampling_mode(SamplingMode::Flat);
    group.throughput(Throughput::Elements(dataset.transitions * FACTOR as u64));
    // The engine `auto` takes for this model on AVX2 and AVX-512 CPUs, and the pure-Rust one of any graph.
    for choice in [BackendChoice::Dense, BackendChoice::Tract] {
        let (mut model, _) =
            CounterfactualModel::open(info.clone(), spec.clone(), choice, &BackendOptions::default()).expect("the engine loads the model");
        group.bench_function(format!("{choice}/factor-{FACTOR}"), |b| {
            b.iter(|| augment(&dataset, &mut model, &options).expect("augment succeeds"))
        });
    }
    group.finish();
}

fn images(c: &mut Criterion) {
    let dataset = Dataset::open(&common::shipped("CTDG_BENCH_IMAGE_DATA", "models/acrobot/demo-images.mcap"))
        .expect("the image demo is valid");
    let dir = tempfile::tempdir().expect("a temporary directory");
    let options = AugmentOptions { factor: FACTOR, ..AugmentOptions::new(dir.path().join("augmented.mcap")) };
    let mut group = c.benchmark_group("augment/images");
    group.sampling_mode(SamplingMode::Flat);
    group.throughput(Throughput::Elements(dataset.transitions * FACTOR as u64));
    for framework in ["s-ctdg-image", "wre-ctdg-image"] {
        let info = ModelInfo::read(&common::repo(&format!("models/acrobot/{framework}.onnx"))).expect("the model loads");
        let spec = info.spec().expect("the model declares its contract");
        for choice in [BackendChoice::Tract, BackendChoice::OrtCpu] {
            // ort-cpu only where ONNX Runtime is found; say so when it is not.
            let mut model = match CounterfactualModel::open(info.clone(), spec.clone(), choice, &BackendOptions::default()) {
                Ok((model, _)) => model,
                Err(e) => {
                    eprintln!("skipping {framework} on {choice}: {e}");
                    continue;
                }
            };
            group.bench_function(format!("{framework}/{choice}/factor-{FACTOR}"), |b| {
                b.iter(|| augment(&dataset, &mut model, &options).expect("augment succeeds"))
            });
        }
    }
    group.finish();
}

criterion_group! { name = benches; config = common::criterion(); targets = end_to_end, images }
criterion_main!(benches);
