//! The dataset layer without a model: decoding the observed transitions of the shipped demo
//! (`models/acrobot/demo.mcap`, or `$CTDG_BENCH_DATA`) by streaming it through `Records` and
//! `decode_transition_into` (into one reused message, as `augment` and `eval` do), and encoding
//! them again with `encode_into`. Throughput is in
//! transitions.
//!
//! ```sh
//! cargo bench --bench mcap
//! ```
use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ctdg_infer::{
    dataset::{decode_transition_into, encode_into, Dataset, Record},
    proto,
};

mod common;

/// Streams the file once, decoding every observed transition into one message; returns how many
/// there were.
fn decode_all(dataset: &Dataset, mut each: impl FnMut(&proto::Transition)) -> u64 {
    let (mut count, mut transition) = (0, proto::Transition::default());
    for record in dataset.records().expect("the dataset opens") {
        if let Record::Message { channel_id, data, .. } = record.expect("the dataset reads") {
            if channel_id == dataset.transitions_channel {
                decode_transition_into(&data, &mut transition).expect("a ctdg.Transition");
                each(&transition);
                count += 1;
            }
        }
    }
    count
}

fn mcap(c: &mut Criterion) {
    let dataset = Dataset::open(&common::data_path()).expect("the dataset is valid");
    let mut transitions = Vec::new();
    decode_all(&dataset, |t| transitions.push(t.clone()));

    let mut group = c.benchmark_group("mcap");
    group.throughput(Throughput::Elements(transitions.len() as u64));
    // Read, decompress and decode the whole file.
    group.bench_function("decode", |b| b.iter(|| decode_all(&dataset, |t| { black_box(t); })));
    // Encode every transition into one reused buffer, as `augment` does.
    let mut buffer = Vec::new();
    group.bench_function("encode", |b| {
        b.iter(|| {
            for t in &transitions {
                encode_into(black_box(t), &mut buffer);
                black_box(buffer.len());
            }
        })
    });
    group.finish();
}

criterion_group! { name = benches; config = common::criterion(); targets = mcap }
criterion_main!(benches);
