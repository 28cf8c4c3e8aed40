//! The tract engine: pure Rust, CPU, no shared library. The model is optimised once, for a
//! symbolic batch so that one plan serves every batch size, or for the one batch size
//! `fixed_batch` names (a controller's single state). With several threads, a batch is cut
//! into contiguous row ranges run side by side, each on its own state of the shared plan:
//! tract's kernels are single-threaded, and independent batches scale better than threads
//! inside one matrix product.
//!
//! ```
//! use ctdg_infer::{backend::{tract::TractEngine, BackendOptions, Engine, Input, Output}, onnx::ModelInfo};
//!
//! // A D3QN policy: state [B, N_S, 6] -> q_values [B, 3].
//! let info = ModelInfo::read("models/acrobot/cql.onnx".as_ref())?;
//! let mut engine = TractEngine::load(&info, 1, &BackendOptions::default())?;
//! let state = vec![0.0f32; 2 * 2 * 6]; // two states of two frames
//! let mut outputs = [Output::named("q_values")];
//! engine.run(&[Input { name: "state", shape: &[2, 2, 6], data: &state }], &mut outputs)?;
//! assert_eq!(outputs[0].shape, [2, 3]); // three Q-values per state
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::sync::Arc;

use tract_onnx::prelude::*;

use super::{BackendOptions, Engine, Input, Output};
use crate::{
    error::{Error, Result},
    onnx::{Dim, ModelInfo},
};

pub struct TractEngine {
    /// One state of the plan per thread.
    states: Vec<TypedSimpleState>,
    /// Graph input names, in the plan's order.
    inputs: Vec<String>,
    /// Graph output names, in the plan's order.
    outputs: Vec<String>,
}

/// Fewer rows than this per thread are run on one thread: splitting would cost more than it saves.
const MIN_ROWS_PER_THREAD: usize = 64;

fn failed(why: impl std::fmt::Display) -> Error {
    Error::Backend { backend: "tract", why: why.to_string() }
}

impl TractEngine {
    /// Loads and optimises the model, with `threads` (at least 1) states of its plan. With
    /// `fixed_batch`, the batch dimension is that number, not a symbol: tract then resolves
    /// every shape once, at optimisation, instead of at each run (what a one-observation
    /// controller wants). With `outputs`, the plan computes those outputs only.
    pub fn load(info: &ModelInfo, threads: usize, options: &BackendOptions) -> Result<TractEngine> {
        let load = || -> TractResult<(Arc<TypedSimplePlan>, Vec<String>, Vec<String>)> {
            let mut model = tract_onnx::onnx().model_for_path(&info.path)?;
            let batch = model.symbols.sym("batch");
            let names: Vec<String> = model
                .input_outlets()?
                .iter()
                .map(|o| model.node(o.node).name.clone())
                .collect();
            for (i, name) in names.iter().enumerate() {
                // Declared shapes from the file, the batch made one shared symbol.
                let Some(shape) = info.input(name).and_then(|t| t.shape.clone()) else { continue };
                let dims: TVec<TDim> = shape
                    .iter()
                    .enumerate()
                    .map(|(axis, d)| match d {
                        _ if axis == 0 => batch.to_dim(),
                        Dim::Fixed(n) => (*n).to_dim(),
                        Dim::Symbol(_) => model.symbols.sym(&format!("{name}_{axis}")).to_dim(),
                    })
                    .collect();
                model.set_input_fact(i, f32::fact(dims).into())?;
            }
            let mut model = model.into_typed()?;
            if !options.outputs.is_empty() {
                let all = output_labels(&model)?;
                let chosen = options
                    .outputs
                    .iter()
                    .map(|name| {
                        all.iter().find(|(_, label)| label == name).map(|(o, _)| *o).ok_or_else(|| {
                            let labels: Vec<&str> = all.iter().map(|(_, l)| l.as_str()).collect();
                            anyhow::anyhow!("the graph has no output `{name}` (it has {})", labels.join(", "))
                        })
                    })
                    .collect::<TractResult<Vec<_>>>()?;
                model.select_output_outlets(&chosen)?;
            }
            let mut model = model.into_decluttered()?;
            if let Some(b) = options.fixed_batch {
                model = model.set_symbols(&[(batch, b.to_dim())].into_iter().collect())?;
            }
            let model = model.into_optimized()?;
            let outputs = output_labels(&model)?.into_iter().map(|(_, label)| label).collect();
            Ok((model.into_runnable()?, names, outputs))
        };
        let (plan, inputs, outputs) = super::contain("tract", || {
            load().map_err(|e| Error::Model { path: info.path.clone(), why: format!("tract cannot load it: {e:#}") })
        })?;
        let states = (0..threads.max(1)).map(|_| plan.spawn().map_err(failed)).collect::<Result<_>>()?;
        Ok(TractEngine { states, inputs, outputs })
    }

    pub fn threads(&self) -> usize {
        self.states.len()
    }

    /// Copies the named outputs of each part's values, end to end, into `outputs`.
    fn collect(&self, parts: &[TVec<TValue>], outputs: &mut [Output]) -> Result<()> {
        for output in outputs.iter_mut() {
            let at = self
                .outputs
                .iter()
                .position(|n| *n == output.name)
                .ok_or_else(|| failed(format!("the graph has no output `{}`", output.name)))?;
            output.shape.clear();
            output.data.clear();
            for part in parts {
                let value = &part[at];
                let plain = value.try_as_plain_ram().map_err(failed)?;
                output.data.extend_from_slice(plain.as_slice::<f32>().map_err(failed)?);
                if output.shape.is_empty() {
                    output.shape.extend_from_slice(value.shape());
                } else {
                    output.shape[0] += value.shape()[0];
                }
            }
        }
        Ok(())
    }
}

/// The graph's outputs with their names (the ONNX output name, or the node's).
fn output_labels(model: &TypedModel) -> TractResult<Vec<(OutletId, String)>> {
    Ok(model
        .output_outlets()?
        .iter()
        .map(|o| (*o, model.outlet_label(*o).unwrap_or(&model.node(o.node).name).to_string()))
        .collect())
}

/// Runs rows `rows` of every input through one state; inputs come in the plan's order.
fn run_rows(state: &mut TypedSimpleState, inputs: &[Input<'_>], rows: std::ops::Range<usize>) -> Result<TVec<TValue>> {
    let tensors = inputs
        .iter()
        .map(|input| {
            let row: usize = input.shape[1..].iter().product();
            let mut shape: TVec<usize> = input.shape.iter().copied().collect(); // inline: no allocation
            shape[0] = rows.len();
            let data = &input.data[rows.start * row..rows.end * row];
            Tensor::from_shape(&shape, data).map(|t| t.into_tvalue()).map_err(failed)
        })
        .collect::<Result<TVec<_>>>()?;
    super::contain("tract", || state.run(tensors).map_err(failed))
}

impl Engine for TractEngine {
    fn name(&self) -> &'static str {
        "tract"
    }

    fn run(&mut self, inputs: &[Input<'_>], outputs: &mut [Output]) -> Result<()> {
        let ordered = self
            .inputs
            .iter()
            .map(|name| {
                inputs
                    .iter()
                    .find(|i| i.name == name)
                    .copied()
                    .ok_or_else(|| failed(format!("no value given for graph input `{name}`")))
            })
            .collect::<Result<TVec<_>>>()?; // inline for up to 4 inputs: no allocation
        let rows = ordered.first().map_or(0, |i| i.shape[0]);
        let per = rows.div_ceil(self.states.len().min(rows / MIN_ROWS_PER_THREAD).max(1));
        // Parts of `per` rows: rounding `per` up can leave fewer parts than states (100 states
        // over 6 401 rows are 98 parts of 66), and none may start past the end.
        let threads = rows.div_ceil(per.max(1)).max(1);
        if threads == 1 {
            let values = run_rows(&mut self.states[0], &ordered, 0..rows)?;
            return self.collect(std::slice::from_ref(&values), outputs);
        }
        let ordered = &ordered;
        let parts: Vec<Result<TVec<TValue>>> = std::thread::scope(|scope| {
            let handles: Vec<_> = self.states[..threads]
                .iter_mut()
                .enumerate()
                .map(|(t, state)| {
                    let range = t * per..((t + 1) * per).min(rows);
                    scope.spawn(move || run_rows(state, ordered, range))
                })
                .collect();
            // `run_rows` contains the workers' panics: each join returns their result.
            handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(failed("a worker stopped")))).collect()
        });
        let parts = parts.into_iter().collect::<Result<Vec<_>>>()?;
        self.collect(&parts, outputs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows split over many states: each part starts within the batch and together they cover
    /// it once, the outputs those of one state (up to the rounding of another row count).
    #[test]
    fn rows_split_over_more_states_than_whole_parts_run_as_on_one() {
        let info = ModelInfo::read(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/acrobot/cql.onnx")).unwrap();
        let rows = 6401;
        let data: Vec<f32> = (0..rows * 12).map(|i| ((i * 7919) % 2000) as f32 / 1000.0 - 1.0).collect();
        let inputs = [Input { name: "state", shape: &[rows, 2, 6], data: &data }];
        let mut want = vec![Output::named("q_values")];
        TractEngine::load(&info, 1, &BackendOptions::default()).unwrap().run(&inputs, &mut want).unwrap();
        let mut got = vec![Output::named("q_values")];
        TractEngine::load(&info, 100, &BackendOptions::default()).unwrap().run(&inputs, &mut got).unwrap();
        assert_eq!(got[0].shape, [rows, 3]);
        let worst = got[0].data.iter().zip(&want[0].data).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0.0f32, f32::max);
        assert!(worst <= 1e-5, "relative error {worst}");
    }
}
