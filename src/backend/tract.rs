//! The tract engine: pure Rust, CPU, no shared library. The model is optimised once for a
//! symbolic batch, so one plan serves every batch size.
use std::sync::Arc;

use tract_onnx::prelude::*;

use super::{Engine, Input, Output};
use crate::{
    error::{Error, Result},
    model::{Dim, ModelInfo},
};

pub struct TractEngine {
    state: TypedSimpleState,
    /// Graph input names, in the plan's order.
    inputs: Vec<String>,
    /// Graph output names, in the plan's order.
    outputs: Vec<String>,
    tensors: TVec<TValue>,
}

fn failed(why: impl std::fmt::Display) -> Error {
    Error::Backend { backend: "tract", why: why.to_string() }
}

impl TractEngine {
    pub fn load(info: &ModelInfo) -> Result<TractEngine> {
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
            let model = model.into_optimized()?;
            let outputs = model
                .output_outlets()?
                .iter()
                .map(|o| model.outlet_label(*o).unwrap_or(&model.node(o.node).name).to_string())
                .collect();
            Ok((model.into_runnable()?, names, outputs))
        };
        let (plan, inputs, outputs) = load().map_err(|e| {
            Error::Model { path: info.path.clone(), why: format!("tract cannot load it: {e:#}") }
        })?;
        let state = plan.spawn().map_err(failed)?;
        Ok(TractEngine { state, inputs, outputs, tensors: TVec::new() })
    }
}

impl Engine for TractEngine {
    fn name(&self) -> &'static str {
        "tract"
    }

    fn run(&mut self, inputs: &[Input<'_>], outputs: &mut [Output]) -> Result<()> {
        self.tensors.clear();
        for name in &self.inputs {
            let input = inputs
                .iter()
                .find(|i| i.name == name)
                .ok_or_else(|| failed(format!("no value given for graph input `{name}`")))?;
            let tensor = Tensor::from_shape(input.shape, input.data).map_err(failed)?;
            self.tensors.push(tensor.into_tvalue());
        }
        let results = self.state.run(std::mem::take(&mut self.tensors)).map_err(failed)?;
        for output in outputs.iter_mut() {
            let at = self
                .outputs
                .iter()
                .position(|n| *n == output.name)
                .ok_or_else(|| failed(format!("the graph has no output `{}`", output.name)))?;
            let value = &results[at];
            let plain = value.try_as_plain_ram().map_err(failed)?;
            let data = plain.as_slice::<f32>().map_err(failed)?;
            output.fill(value.shape().iter().copied(), data);
        }
        Ok(())
    }
}
