//! The model layer: what an exported ONNX file declares (contract §2) and the counterfactual
//! interface (§2.1) on top of any [`Engine`]. It knows nothing of MCAP.
//!
//! [`ModelInfo::read`] decodes only the parts of the ONNX protobuf it needs (metadata, graph
//! inputs and outputs, opset), so it works without loading a backend; [`CounterfactualModel`]
//! checks the interface against the [`Spec`] and runs batches through an engine.
//!
//! ```no_run
//! use ctdg_infer::{backend::{self, BackendChoice, BackendOptions}, model::{Batch, ModelInfo}};
//!
//! let info = ModelInfo::read("models/acrobot/s-ctdg.onnx".as_ref())?;
//! let spec = info.spec()?;
//! let selection = backend::open(BackendChoice::Tract, &info, &BackendOptions::default())?;
//! let mut model = ctdg_infer::model::CounterfactualModel::new(info, spec.clone(), selection.engine)?;
//! let mut batch = Batch::new(&spec);
//! batch.push(&[0.0; 12], &[0.0; 6], &[1.0, 0.0, 0.0], &[0.0, 0.0, 1.0]); // one row
//! let out = model.predict(&batch)?;
//! assert_eq!(out.cf_next_state.len(), 6); // [1, D]
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

use prost::Message;
use serde::Serialize;

use crate::{
    backend::{Engine, Input, Output},
    contract::{Spec, StateKind},
    error::{Error, Result},
};

/// The subset of `onnx.proto` read here (prost skips every other field); `bench` also writes
/// its one-node graph with it.
pub(crate) mod onnx {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        #[prost(int64, tag = "1")]
        pub ir_version: i64,
        #[prost(string, tag = "2")]
        pub producer_name: String,
        #[prost(message, optional, tag = "7")]
        pub graph: Option<GraphProto>,
        #[prost(message, repeated, tag = "8")]
        pub opset_import: Vec<OperatorSetIdProto>,
        #[prost(message, repeated, tag = "14")]
        pub metadata_props: Vec<StringStringEntryProto>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OperatorSetIdProto {
        #[prost(string, tag = "1")]
        pub domain: String,
        #[prost(int64, tag = "2")]
        pub version: i64,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct StringStringEntryProto {
        #[prost(string, tag = "1")]
        pub key: String,
        #[prost(string, tag = "2")]
        pub value: String,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct GraphProto {
        #[prost(message, repeated, tag = "1")]
        pub node: Vec<NodeProto>,
        #[prost(string, tag = "2")]
        pub name: String,
        #[prost(message, repeated, tag = "5")]
        pub initializer: Vec<TensorProto>,
        #[prost(message, repeated, tag = "11")]
        pub input: Vec<ValueInfoProto>,
        #[prost(message, repeated, tag = "12")]
        pub output: Vec<ValueInfoProto>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct NodeProto {
        #[prost(string, repeated, tag = "1")]
        pub input: Vec<String>,
        #[prost(string, repeated, tag = "2")]
        pub output: Vec<String>,
        #[prost(string, tag = "4")]
        pub op_type: String,
        #[prost(message, repeated, tag = "5")]
        pub attribute: Vec<AttributeProto>,
    }
    /// onnx.proto is proto2: `f` and `i` are optional, and absent is not zero (Gemm's alpha).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct AttributeProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(float, optional, tag = "2")]
        pub f: Option<f32>,
        #[prost(int64, optional, tag = "3")]
        pub i: Option<i64>,
        #[prost(message, optional, tag = "5")]
        pub t: Option<TensorProto>,
        /// `AttributeType`: 1 float, 2 int, 4 tensor.
        #[prost(int32, optional, tag = "20")]
        pub r#type: Option<i32>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorProto {
        #[prost(int64, repeated, tag = "1")]
        pub dims: Vec<i64>,
        #[prost(int32, tag = "2")]
        pub data_type: i32,
        #[prost(float, repeated, tag = "4")]
        pub float_data: Vec<f32>,
        #[prost(int64, repeated, tag = "7")]
        pub int64_data: Vec<i64>,
        #[prost(string, tag = "8")]
        pub name: String,
        #[prost(bytes = "vec", tag = "9")]
        pub raw_data: Vec<u8>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ValueInfoProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, optional, tag = "2")]
        pub r#type: Option<TypeProto>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TypeProto {
        #[prost(message, optional, tag = "1")]
        pub tensor_type: Option<TensorTypeProto>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorTypeProto {
        #[prost(int32, tag = "1")]
        pub elem_type: i32,
        #[prost(message, optional, tag = "2")]
        pub shape: Option<TensorShapeProto>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShapeProto {
        #[prost(message, repeated, tag = "1")]
        pub dim: Vec<Dimension>,
    }
    /// `value` is a oneof in onnx.proto; on the wire that is two optional fields.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Dimension {
        #[prost(int64, optional, tag = "1")]
        pub dim_value: Option<i64>,
        #[prost(string, optional, tag = "2")]
        pub dim_param: Option<String>,
    }
}

/// One dimension of a declared tensor shape.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum Dim {
    Fixed(i64),
    Symbol(String),
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Dim::Fixed(n) => write!(f, "{n}"),
            Dim::Symbol(s) if s.is_empty() => f.write_str("?"),
            Dim::Symbol(s) => f.write_str(s),
        }
    }
}

/// A graph input or output.
#[derive(Debug, Clone, Serialize)]
pub struct TensorInfo {
    pub name: String,
    /// ONNX element type name (`float`, `int64`, ...).
    pub dtype: &'static str,
    /// `None` when the file declares no shape.
    pub shape: Option<Vec<Dim>>,
}

impl TensorInfo {
    pub fn shape_text(&self) -> String {
        match &self.shape {
            Some(dims) => format!("[{}]", dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
            None => "(no shape)".into(),
        }
    }
}

fn dtype_name(elem_type: i32) -> &'static str {
    match elem_type {
        1 => "float",
        2 => "uint8",
        3 => "int8",
        6 => "int32",
        7 => "int64",
        9 => "bool",
        10 => "float16",
        11 => "double",
        16 => "bfloat16",
        _ => "other",
    }
}

/// What an ONNX file declares, read without any backend.
#[derive(Debug, Clone, Serialize)]
pub struct ModelInfo {
    pub path: PathBuf,
    /// `metadata_props`, all of them.
    pub metadata: BTreeMap<String, String>,
    pub inputs: Vec<TensorInfo>,
    pub outputs: Vec<TensorInfo>,
    /// Version of the default (`ai.onnx`) opset.
    pub opset: Option<i64>,
    pub producer: String,
    /// Multiply-adds times two per batch row in the graph's `MatMul` and `Gemm` nodes with a
    /// constant weight matrix: what the throughput figures of `bench` are measured against.
    pub flops_per_row: u64,
}

impl ModelInfo {
    pub fn read(path: &Path) -> Result<ModelInfo> {
        let bad = |why: String| Error::Model { path: path.to_path_buf(), why };
        let meta = std::fs::metadata(path).map_err(Error::io(path))?;
        if !meta.is_file() {
            // The engines open the file again by its path, which a pipe cannot serve.
            return Err(bad("not a regular file: a model is read by path, more than once; save it to a file".into()));
        }
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        let model = onnx::ModelProto::decode(bytes.as_slice())
            .map_err(|e| bad(format!("not an ONNX model (protobuf decoding failed: {e})")))?;
        let graph = model
            .graph
            .filter(|g| !g.output.is_empty())
            .ok_or_else(|| bad("not an ONNX model (no graph with outputs)".into()))?;
        check_constants(&graph).map_err(|why| bad(format!("damaged ONNX model: {why}")))?;
        let tensors = |values: Vec<onnx::ValueInfoProto>| -> Vec<TensorInfo> {
            values
                .into_iter()
                .map(|v| {
                    let tensor = v.r#type.and_then(|t| t.tensor_type);
                    TensorInfo {
                        name: v.name,
                        dtype: tensor.as_ref().map_or("other", |t| dtype_name(t.elem_type)),
                        shape: tensor.and_then(|t| t.shape).map(|s| {
                            s.dim
                                .into_iter()
                                .map(|d| match (d.dim_value, d.dim_param) {
                                    (Some(n), _) => Dim::Fixed(n),
                                    (None, p) => Dim::Symbol(p.unwrap_or_default()),
                                })
                                .collect()
                        }),
                    }
                })
                .collect()
        };
        let weights: BTreeMap<&str, &[i64]> =
            graph.initializer.iter().map(|t| (t.name.as_str(), t.dims.as_slice())).collect();
        let flops_per_row = graph
            .node
            .iter()
            .filter(|n| n.op_type == "MatMul" || n.op_type == "Gemm")
            .filter_map(|n| match n.input.get(1).and_then(|w| weights.get(w.as_str())) {
                Some([k, n]) => Some(2 * (*k as u64) * (*n as u64)),
                _ => None,
            })
            .sum();
        Ok(ModelInfo {
            path: path.to_path_buf(),
            flops_per_row,
            metadata: model.metadata_props.into_iter().map(|e| (e.key, e.value)).collect(),
            inputs: tensors(graph.input),
            outputs: tensors(graph.output),
            opset: model
                .opset_import
                .iter()
                .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
                .map(|o| o.version),
            producer: model.producer_name,
        })
    }

    fn error(&self, why: String) -> Error {
        Error::Model { path: self.path.clone(), why }
    }

    pub fn get(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    /// The contract metadata (§2.3) as a [`Spec`].
    pub fn spec(&self) -> Result<Spec> {
        Spec::from_map(&self.metadata, "ctdg.", &format!("model {}", self.path.display()))
    }

    pub fn input(&self, name: &str) -> Option<&TensorInfo> {
        self.inputs.iter().find(|t| t.name == name)
    }

    pub fn output(&self, name: &str) -> Option<&TensorInfo> {
        self.outputs.iter().find(|t| t.name == name)
    }
}

/// Bytes per element of the ONNX tensor types of fixed width.
fn element_size(data_type: i32) -> Option<u64> {
    Some(match data_type {
        2 | 3 | 9 => 1,     // uint8, int8, bool
        4 | 5 | 10 | 16 => 2, // uint16, int16, float16, bfloat16
        1 | 6 | 12 => 4,    // float, int32, uint32
        7 | 11 | 13 => 8,   // int64, double, uint64
        _ => return None,
    })
}

/// Checks every constant of the graph (initializers and `Constant` nodes' tensors): its
/// declared shape must be the data it carries. An engine allocates a constant by its shape
/// before it reads the data, so a damaged dimension would otherwise ask for any amount of
/// memory. Tensors that carry no data here (stored outside the file) are left to the engine.
fn check_constants(graph: &onnx::GraphProto) -> std::result::Result<(), String> {
    let attributes = graph.node.iter().flat_map(|n| &n.attribute).filter_map(|a| a.t.as_ref());
    for t in graph.initializer.iter().chain(attributes) {
        let count = t
            .dims
            .iter()
            .try_fold(1u64, |n, &d| u64::try_from(d).ok().and_then(|d| n.checked_mul(d)))
            .ok_or_else(|| format!("constant `{}` has the shape {:?}", t.name, t.dims))?;
        let carried = if !t.raw_data.is_empty() {
            let bytes = t.raw_data.len() as u64;
            element_size(t.data_type).map(|size| (bytes / size, bytes.is_multiple_of(size)))
        } else if !t.float_data.is_empty() {
            Some((t.float_data.len() as u64, true))
        } else if !t.int64_data.is_empty() {
            Some((t.int64_data.len() as u64, true))
        } else {
            None
        };
        match carried {
            Some((n, whole)) if n != count || !whole => {
                return Err(format!(
                    "constant `{}` declares the shape {:?} ({count} values) and carries {n}",
                    t.name, t.dims
                ))
            }
            _ => {}
        }
    }
    Ok(())
}

/// Checks that a declared tensor is float32 of the expected dims: the first a symbolic batch,
/// the others equal to `dims` where the file fixes them.
pub(crate) fn check_tensor(info: &ModelInfo, tensor: Option<&TensorInfo>, role: &str, name: &str, dims: &[usize]) -> Result<()> {
    let tensor = tensor.ok_or_else(|| {
        info.error(format!("has no {role} `{name}`; the contract's counterfactual interface (§2.1) needs it"))
    })?;
    let expected = format!(
        "[batch, {}]",
        dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
    );
    if tensor.dtype != "float" {
        return Err(info.error(format!("{role} `{name}` is {}, the contract wants float32", tensor.dtype)));
    }
    let Some(shape) = &tensor.shape else { return Ok(()) };
    let fits = shape.len() == dims.len() + 1
        && matches!(shape[0], Dim::Symbol(_))
        && shape[1..].iter().zip(dims).all(|(d, want)| match d {
            Dim::Fixed(n) => *n == *want as i64,
            Dim::Symbol(_) => true,
        });
    if !fits {
        return Err(info.error(format!(
            "{role} `{name}` has shape {}, the dataset needs {expected} (batch symbolic)",
            tensor.shape_text()
        )));
    }
    Ok(())
}

/// One batch of rows for a counterfactual model, laid out as its inputs (§2.1).
#[derive(Debug, Clone)]
pub struct Batch {
    /// [B, N_S, D]
    pub state: Vec<f32>,
    /// [B, D]
    pub next_state: Vec<f32>,
    /// [B, A]
    pub action: Vec<f32>,
    /// [B, A]
    pub cf_action: Vec<f32>,
    stack_len: usize,
    state_dim: usize,
    action_width: usize,
}

impl Batch {
    pub fn new(spec: &Spec) -> Batch {
        Batch {
            state: Vec::new(),
            next_state: Vec::new(),
            action: Vec::new(),
            cf_action: Vec::new(),
            stack_len: spec.stack_len,
            state_dim: spec.state_dim.unwrap_or(0),
            action_width: spec.action_width(),
        }
    }

    pub fn rows(&self) -> usize {
        self.next_state.len() / self.state_dim.max(1)
    }

    pub fn clear(&mut self) {
        self.state.clear();
        self.next_state.clear();
        self.action.clear();
        self.cf_action.clear();
    }

    /// Appends one row. Panics on lengths that disagree with the spec: callers validate data.
    pub fn push(&mut self, state: &[f32], next_state: &[f32], action: &[f32], cf_action: &[f32]) {
        assert_eq!(state.len(), self.stack_len * self.state_dim);
        assert_eq!(next_state.len(), self.state_dim);
        assert_eq!(action.len(), self.action_width);
        assert_eq!(cf_action.len(), self.action_width);
        self.state.extend_from_slice(state);
        self.next_state.extend_from_slice(next_state);
        self.action.extend_from_slice(action);
        self.cf_action.extend_from_slice(cf_action);
    }
}

/// A counterfactual model's outputs for one batch, row-major, borrowed from the engine's
/// reused output buffers.
#[derive(Debug, Clone, Copy)]
pub struct Prediction<'a> {
    /// [B, D]
    pub cf_next_state: &'a [f32],
    /// [B]
    pub cf_reward: &'a [f32],
    /// [B] probabilities, when the model has the optional `cf_terminated` output.
    pub cf_terminated: Option<&'a [f32]>,
}

/// A counterfactual model (§2.1) of numeric states, bound to an engine.
pub struct CounterfactualModel {
    pub info: ModelInfo,
    pub spec: Spec,
    engine: Box<dyn Engine>,
    outputs: Vec<Output>,
}

impl CounterfactualModel {
    /// Checks kind, framework and the interface's names and shapes against `spec`.
    pub fn new(info: ModelInfo, spec: Spec, engine: Box<dyn Engine>) -> Result<CounterfactualModel> {
        let names = CounterfactualModel::check(&info, &spec)?;
        let outputs = names.into_iter().map(Output::named).collect();
        Ok(CounterfactualModel { info, spec, engine, outputs })
    }

    /// The checks of [`CounterfactualModel::new`], without an engine: run them before
    /// building one, which trusts the declared shapes. Returns the outputs to compute.
    pub fn check(info: &ModelInfo, spec: &Spec) -> Result<Vec<&'static str>> {
        match info.get("ctdg.kind") {
            Some("counterfactual") => {}
            other => {
                return Err(info.error(format!(
                    "`ctdg.kind` is {}, not `counterfactual`: this is not a counterfactual model",
                    other.map_or("absent".to_string(), |k| format!("`{k}`"))
                )))
            }
        }
        if spec.state_kind == StateKind::Image {
            return Err(info.error(
                "image-state models are not supported by this version of ctdg-infer (numeric states only)".into(),
            ));
        }
        let (n, d, a) = (spec.stack_len, spec.state_dim.unwrap_or(0), spec.action_width());
        check_tensor(info, info.input("state"), "input", "state", &[n, d])?;
        check_tensor(info, info.input("next_state"), "input", "next_state", &[d])?;
        check_tensor(info, info.input("action"), "input", "action", &[a])?;
        check_tensor(info, info.input("cf_action"), "input", "cf_action", &[a])?;
        check_tensor(info, info.output("cf_next_state"), "output", "cf_next_state", &[d])?;
        check_tensor(info, info.output("cf_reward"), "output", "cf_reward", &[1])?;
        let mut names = vec!["cf_next_state", "cf_reward"];
        if info.output("cf_terminated").is_some() {
            check_tensor(info, info.output("cf_terminated"), "output", "cf_terminated", &[1])?;
            names.push("cf_terminated");
        }
        Ok(names)
    }

    pub fn engine(&self) -> &dyn Engine {
        self.engine.as_ref()
    }

    /// Abduction and prediction for every row of `batch` (Algorithm 1 for WRe-CTDG, the
    /// supervised G_sup for S-CTDG: the graph decides, the interface is the same).
    pub fn predict(&mut self, batch: &Batch) -> Result<Prediction<'_>> {
        let b = batch.rows();
        let (n, d, a) = (self.spec.stack_len, self.spec.state_dim.unwrap_or(0), self.spec.action_width());
        let inputs = [
            Input { name: "state", shape: &[b, n, d], data: &batch.state },
            Input { name: "next_state", shape: &[b, d], data: &batch.next_state },
            Input { name: "action", shape: &[b, a], data: &batch.action },
            Input { name: "cf_action", shape: &[b, a], data: &batch.cf_action },
        ];
        self.engine.run(&inputs, &mut self.outputs)?;
        let wanted = [b * d, b, b];
        for (output, want) in self.outputs.iter().zip(wanted) {
            if output.data.len() != want {
                return Err(Error::Backend {
                    backend: self.engine.name(),
                    why: format!(
                        "output `{}` has shape {:?} for a batch of {b}; expected {want} values",
                        output.name, output.shape
                    ),
                });
            }
        }
        Ok(Prediction {
            cf_next_state: &self.outputs[0].data,
            cf_reward: &self.outputs[1].data,
            cf_terminated: self.outputs.get(2).map(|o| o.data.as_slice()),
        })
    }
}
