//! `ctdg-infer bench`: inference throughput per backend and batch size, against this
//! machine's float32 GEMM ceiling measured on the spot. It knows models and engines, not MCAP.
//!
//! The ceiling is measured with the same engines: a one-node ONNX graph, `y = x · W` with
//! x [4096, 1024] and W [1024, 1024] (8.6 GFLOP a run), is written to a temporary file and run
//! on every CPU backend available; the best GFLOP/s over [`CEILING_SECONDS`] is the ceiling.
//! A model's work per row is [`ModelInfo::flops_per_row`] (its matrix products), so its
//! share of the ceiling is `rows/s × flops per row / ceiling`.
//!
//! ```no_run
//! use ctdg_infer::{backend::{BackendChoice, BackendOptions}, bench, model::ModelInfo};
//!
//! let info = ModelInfo::read("models/acrobot/s-ctdg.onnx".as_ref())?;
//! let options = BackendOptions::default();
//! let ceiling = bench::ceiling(&[BackendChoice::Tract], &options)?;
//! let row = bench::measure(&info, BackendChoice::Tract, &options, 4096, 2.0)?;
//! println!("{:.0} rows/s, {:.0}% of {:.1} GFLOP/s", row.rows_per_second,
//!          100.0 * row.gflops(info.flops_per_row) / ceiling.gflops, ceiling.gflops);
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::time::{Duration, Instant};

use prost::Message;
use serde::Serialize;

use crate::{
    backend::{self, BackendChoice, BackendOptions, Input, Output},
    error::{Error, Result},
    model::{Dim, ModelInfo},
};

/// Seconds each backend spends on the ceiling's matrix product.
pub const CEILING_SECONDS: f64 = 1.5;
const CEILING_M: usize = 4096;
const CEILING_K: usize = 1024;

/// The measured float32 GEMM ceiling.
#[derive(Debug, Clone, Serialize)]
pub struct Ceiling {
    pub gflops: f64,
    /// The backend that reached it, and every backend's figure.
    pub best: &'static str,
    pub per_backend: Vec<(&'static str, f64)>,
    pub how: String,
}

/// One backend at one batch size.
#[derive(Debug, Clone, Serialize)]
pub struct Measurement {
    pub backend: &'static str,
    pub batch: usize,
    pub runs: usize,
    pub median_us: f64,
    pub p99_us: f64,
    pub rows_per_second: f64,
}

impl Measurement {
    pub fn gflops(&self, flops_per_row: u64) -> f64 {
        self.rows_per_second * flops_per_row as f64 * 1e-9
    }
}

/// The ceiling's graph, `y [batch, K] = x [batch, K] · W [K, K]`, as ONNX bytes; W is fixed
/// pseudo-random data so no kernel can take a shortcut on zeros.
fn matmul_model() -> Vec<u8> {
    use crate::model::onnx;
    let value = |name: &str| onnx::ValueInfoProto {
        name: name.into(),
        r#type: Some(onnx::TypeProto {
            tensor_type: Some(onnx::TensorTypeProto {
                elem_type: 1,
                shape: Some(onnx::TensorShapeProto {
                    dim: vec![
                        onnx::Dimension { dim_value: None, dim_param: Some("batch".into()) },
                        onnx::Dimension { dim_value: Some(CEILING_K as i64), dim_param: None },
                    ],
                }),
            }),
        }),
    };
    let mut seed = 0x2545_F491_4F6C_DD1Du64;
    let raw: Vec<u8> = (0..CEILING_K * CEILING_K)
        .flat_map(|_| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5).to_le_bytes()
        })
        .collect();
    let model = onnx::ModelProto {
        ir_version: 8,
        producer_name: "ctdg-infer bench".into(),
        graph: Some(onnx::GraphProto {
            node: vec![onnx::NodeProto { input: vec!["x".into(), "w".into()], output: vec!["y".into()], op_type: "MatMul".into(), ..Default::default() }],
            name: "gemm-ceiling".into(),
            initializer: vec![onnx::TensorProto {
                dims: vec![CEILING_K as i64, CEILING_K as i64],
                data_type: 1,
                name: "w".into(),
                raw_data: raw,
                ..Default::default()
            }],
            input: vec![value("x")],
            output: vec![value("y")],
        }),
        opset_import: vec![onnx::OperatorSetIdProto { domain: String::new(), version: 17 }],
        metadata_props: Vec::new(),
    };
    model.encode_to_vec()
}

/// Measures the GEMM ceiling on each of `backends` that can be opened (see the module docs).
pub fn ceiling(backends: &[BackendChoice], options: &BackendOptions) -> Result<Ceiling> {
    /// The graph's file, removed however this function ends.
    struct Scratch(std::path::PathBuf);
    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
    let scratch = Scratch(std::env::temp_dir().join(format!("ctdg-gemm-ceiling-{}.onnx", std::process::id())));
    std::fs::write(&scratch.0, matmul_model()).map_err(Error::io(&scratch.0))?;
    let info = ModelInfo::read(&scratch.0)?;
    let mut per_backend = Vec::new();
    for &choice in backends {
        if let Ok(m) = measure(&info, choice, options, CEILING_M, CEILING_SECONDS) {
            per_backend.push((m.backend, m.gflops(info.flops_per_row)));
        }
    }
    let (best, gflops) = per_backend
        .iter()
        .copied()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .ok_or_else(|| Error::Usage("no backend could run the GEMM ceiling's matrix product".into()))?;
    let threads = options.threads.unwrap_or_else(backend::cores);
    let how = format!(
        "best float32 GFLOP/s of {} on y = x·W, x [{CEILING_M}, {CEILING_K}], W [{CEILING_K}, {CEILING_K}], {threads} thread(s), {CEILING_SECONDS} s each",
        per_backend.iter().map(|(b, g)| format!("{b} {g:.1}")).collect::<Vec<_>>().join(", ")
    );
    Ok(Ceiling { gflops, best, per_backend, how })
}

/// Runs `info`'s model on `choice` at batch size `batch` for about `seconds` after a warm-up,
/// with inputs of pseudo-random values in [-1, 1).
pub fn measure(info: &ModelInfo, choice: BackendChoice, options: &BackendOptions, batch: usize, seconds: f64) -> Result<Measurement> {
    // Batch 1 is served the way a controller is: a plan built for exactly one row.
    let options = BackendOptions { fixed_batch: (batch == 1).then_some(1), ..options.clone() };
    let mut engine = backend::open(choice, info, &options)?.engine;
    let shapes: Vec<Vec<usize>> = info
        .inputs
        .iter()
        .map(|input| {
            let dims = input.shape.as_deref().unwrap_or_default();
            std::iter::once(Ok(batch))
                .chain(dims.iter().skip(1).map(|d| match d {
                    Dim::Fixed(n) => Ok(*n as usize),
                    Dim::Symbol(s) => Err(Error::Usage(format!("input `{}` has a symbolic dimension `{s}` besides the batch", input.name))),
                }))
                .collect()
        })
        .collect::<Result<_>>()?;
    let data: Vec<Vec<f32>> = shapes
        .iter()
        .map(|shape| (0..shape.iter().product::<usize>()).map(|i| ((i * 7919 % 2000) as f32 / 1000.0) - 1.0).collect())
        .collect();
    let inputs: Vec<Input> = info
        .inputs
        .iter()
        .zip(shapes.iter().zip(&data))
        .map(|(t, (shape, data))| Input { name: &t.name, shape, data })
        .collect();
    // Every float output (a D3QN's int64 `action` is its `q_values`' argmax: nothing more to time).
    let mut outputs: Vec<Output> = info.outputs.iter().filter(|t| t.dtype == "float").map(|t| Output::named(&t.name)).collect();

    // Warm-up: the first runs pay for allocation, and CUDA's for kernel selection.
    let warm = Instant::now();
    for _ in 0..3 {
        engine.run(&inputs, &mut outputs)?;
    }
    let budget = Duration::from_secs_f64(seconds.max(warm.elapsed().as_secs_f64() / 3.0));
    let mut times = Vec::new();
    let started = Instant::now();
    while started.elapsed() < budget || times.len() < 3 {
        let t = Instant::now();
        engine.run(&inputs, &mut outputs)?;
        times.push(t.elapsed().as_secs_f64());
    }
    let total: f64 = times.iter().sum();
    times.sort_by(f64::total_cmp);
    let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize] * 1e6;
    Ok(Measurement {
        backend: engine.name(),
        batch,
        runs: times.len(),
        median_us: at(0.5),
        p99_us: at(0.99),
        rows_per_second: (batch * times.len()) as f64 / total,
    })
}
