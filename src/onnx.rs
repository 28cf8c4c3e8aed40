//! What an exported ONNX file declares, read without any engine: its metadata, its graph's
//! inputs and outputs with their shapes ([`ModelInfo`], [`TensorInfo`], [`Dim`]), and the opset.
//! The layer below [`backend`](crate::backend): engines are opened from a [`ModelInfo`], and
//! the narrow pure-Rust ones lower the graph from the same protobuf subset (`pb`), so a
//! file is described once. It knows nothing of what the contract's tensors mean; the
//! counterfactual interface on top of an engine is [`model`](crate::model).
//!
//! [`ModelInfo::read`] decodes only the parts of the protobuf it needs, and refuses a file
//! whose constants' declared shapes disagree with their data before any engine allocates them.
//!
//! ```no_run
//! use ctdg_infer::onnx::ModelInfo;
//!
//! let info = ModelInfo::read("models/acrobot/s-ctdg.onnx".as_ref())?;
//! println!("opset {:?}: {} in, {} out", info.opset, info.inputs.len(), info.outputs.len());
//! assert_eq!(info.get("ctdg.kind"), Some("counterfactual"));
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

use prost::Message;
use serde::Serialize;

use crate::{
    contract::Spec,
    error::{Error, Result},
};

/// The subset of `onnx.proto` read here (prost skips every other field); `bench` also writes
/// its ceiling's chain of products with it.
pub(crate) mod pb {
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
        #[prost(message, repeated, tag = "13")]
        pub value_info: Vec<ValueInfoProto>,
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
        #[prost(string, tag = "7")]
        pub domain: String,
    }
    impl NodeProto {
        /// Whether the operator is ONNX's own (the default domain), not another's of the same name.
        pub fn is_onnx(&self) -> bool {
            self.domain.is_empty() || self.domain == "ai.onnx"
        }

        /// The name errors give the node: its first output's.
        pub fn output_name(&self) -> &str {
            self.output.first().map_or("", String::as_str)
        }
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
        #[prost(float, repeated, tag = "7")]
        pub floats: Vec<f32>,
        #[prost(int64, repeated, tag = "8")]
        pub ints: Vec<i64>,
        /// `AttributeType`: 1 float, 2 int, 4 tensor, 6 floats, 7 ints.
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

/// How [`ModelInfo::read`]'s refusal of bytes that are no ONNX model at all begins (`inspect`
/// tells such a file from a model it can read but not accept by it).
pub(crate) const NOT_ONNX: &str = "not an ONNX model";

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
    /// The graph's inputs that a caller feeds: those with an initializer of their name (an
    /// exporter's `keep_initializers_as_inputs`) are the model's constants, and left out.
    pub inputs: Vec<TensorInfo>,
    pub outputs: Vec<TensorInfo>,
    /// Version of the default (`ai.onnx`) opset.
    pub opset: Option<i64>,
    pub producer: String,
    /// Multiply-adds times two per batch row in the graph's products of a constant weight
    /// (the private `flops_per_row` below): what the throughput figures of `bench` are measured against; 0 when
    /// they cannot all be counted.
    pub flops_per_row: u64,
    /// The first node that may give two rows with the same inputs different outputs, and why
    /// (ONNX's random operators, a `Dropout` in training mode, control flow, other domains);
    /// `None` when every output is a function of the inputs alone.
    pub random_node: Option<String>,
}

/// The first node of `graph` whose outputs may differ between calls or between rows with the
/// same inputs, described: ONNX's random operators (`RandomNormal`, `RandomUniform`, their
/// `Like` forms, `Multinomial`, `Bernoulli`), a `Dropout` given its `training_mode` input, a
/// control-flow node (`If`, `Loop`, `Scan`: their subgraphs are not read here) and any
/// operator outside the default domain, whose meaning is not known here.
fn random_node(graph: &pb::GraphProto) -> Option<String> {
    graph.node.iter().find_map(|n| {
        let why = match n.op_type.as_str() {
            _ if !n.is_onnx() => "an operator of another domain",
            "RandomNormal" | "RandomNormalLike" | "RandomUniform" | "RandomUniformLike" | "Multinomial" | "Bernoulli" => {
                "draws at random"
            }
            "Dropout" if n.input.get(2).is_some_and(|m| !m.is_empty()) => "may drop at random (its training_mode input)",
            "If" | "Loop" | "Scan" => "a subgraph not read here",
            _ => return None,
        };
        Some(format!("`{}` ({}{}{}): {why}", n.output_name(), n.domain, if n.domain.is_empty() { "" } else { "." }, n.op_type))
    })
}

/// Multiply-adds times two per batch row in the products of a constant weight that the graph's
/// outputs need: `MatMul` and `Gemm` (weight [K, N]: 2 K N for each K values of a row of its
/// input), `Conv` (weight [C_out, C_in / g, kH, kW]: 2 C_in/g kH kW per output value) and
/// `ConvTranspose` (weight [C_in, C_out / g, kH, kW]: 2 C_out/g kH kW per input value), the
/// values per row read from the shapes the graph declares (`value_info`; a product's input of no
/// declared shape is one row of K). A product no output reads, or of two constants, is no work
/// of a row. A convolution whose shape is not declared makes the count 0, "not counted": a
/// partial count would understate every figure `bench` derives from it. So does a dimension
/// that is negative or a count that overflows, which only a damaged file declares.
fn flops_per_row(graph: &pb::GraphProto) -> u64 {
    let weights: BTreeMap<&str, &[i64]> = graph.initializer.iter().map(|t| (t.name.as_str(), t.dims.as_slice())).collect();
    let constant = |name: &str| {
        weights.contains_key(name) || graph.node.iter().any(|n| n.op_type == "Constant" && n.output.iter().any(|o| o == name))
    };
    // What the outputs read, back through the nodes (a graph's nodes are in topological order).
    let mut needed: std::collections::HashSet<&str> = graph.output.iter().map(|o| o.name.as_str()).collect();
    let mut live = vec![false; graph.node.len()];
    for (at, n) in graph.node.iter().enumerate().rev() {
        if n.output.iter().any(|o| needed.contains(o.as_str())) {
            live[at] = true;
            needed.extend(n.input.iter().map(String::as_str));
        }
    }
    // The product of dimensions, none negative (or absent) and no overflow.
    fn product(dims: impl IntoIterator<Item = Option<i64>>) -> Option<u64> {
        dims.into_iter().try_fold(1u64, |acc, d| acc.checked_mul(u64::try_from(d?).ok()?))
    }
    // Values per batch row of each tensor whose dimensions after the first are all fixed.
    let per_row: BTreeMap<&str, u64> = [&graph.input, &graph.output, &graph.value_info]
        .into_iter()
        .flatten()
        .filter_map(|v| {
            let dims = &v.r#type.as_ref()?.tensor_type.as_ref()?.shape.as_ref()?.dim;
            Some((v.name.as_str(), product(dims.iter().skip(1).map(|d| d.dim_value))?))
        })
        .collect();
    let mut total = 0u64;
    for (node, _) in graph.node.iter().zip(&live).filter(|(n, live)| **live && !n.input.first().is_some_and(|x| constant(x))) {
        let weight = node.input.get(1).and_then(|w| weights.get(w.as_str()));
        let conv = |values: Option<&String>| -> Option<u64> {
            let [_, c, kh, kw] = **weight? else { return None };
            product([2, c, kh, kw].map(Some))?.checked_mul(*per_row.get(values?.as_str())?)
        };
        let flops = match (node.op_type.as_str(), weight) {
            ("MatMul", Some(&&[k, n])) => {
                // Each K values of a row of more axes ([T, K] rows: T products of a vector).
                let values = node.input.first().and_then(|x| per_row.get(x.as_str()));
                let vectors = match (values, u64::try_from(k)) {
                    (Some(&values), Ok(k)) if k > 0 && values % k == 0 => (values / k).max(1),
                    _ => 1,
                };
                product([2, k, n].map(Some)).and_then(|f| f.checked_mul(vectors))
            }
            ("Gemm", Some(&&[k, n])) => product([2, k, n].map(Some)),
            ("Conv", _) => conv(node.output.first()),
            ("ConvTranspose", _) => conv(node.input.first()),
            _ => Some(0),
        };
        match flops.and_then(|f| total.checked_add(f)) {
            Some(sum) => total = sum,
            None => return 0,
        }
    }
    total
}

/// The earliest default-domain opset a contract model may use (§2).
pub const MIN_OPSET: i64 = 17;

impl ModelInfo {
    pub fn read(path: &Path) -> Result<ModelInfo> {
        let bad = |why: String| Error::Model { path: path.to_path_buf(), why };
        let meta = std::fs::metadata(path).map_err(Error::io(path))?;
        if !meta.is_file() {
            // The engines open the file again by its path, which a pipe cannot serve.
            return Err(bad("not a regular file: a model is read by path, more than once; save it to a file".into()));
        }
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        let model = pb::ModelProto::decode(bytes.as_slice())
            .map_err(|e| bad(format!("{NOT_ONNX} (protobuf decoding failed: {e})")))?;
        let graph = model
            .graph
            .filter(|g| !g.output.is_empty())
            .ok_or_else(|| bad(format!("{NOT_ONNX} (no graph with outputs)")))?;
        check_constants(&graph).map_err(|why| bad(format!("damaged ONNX model: {why}")))?;
        let tensors = |values: Vec<pb::ValueInfoProto>| -> Vec<TensorInfo> {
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
        let (flops_per_row, random_node) = (flops_per_row(&graph), random_node(&graph));
        // ONNX's checker refuses a key twice; taking either value would read a contract the
        // file does not state.
        let mut metadata = BTreeMap::new();
        for entry in model.metadata_props {
            match metadata.entry(entry.key) {
                std::collections::btree_map::Entry::Vacant(key) => {
                    key.insert(entry.value);
                }
                std::collections::btree_map::Entry::Occupied(first) => {
                    return Err(bad(format!(
                        "damaged ONNX model: metadata key `{}` appears twice (`{}`, `{}`)",
                        first.key(),
                        first.get(),
                        entry.value
                    )))
                }
            }
        }
        Ok(ModelInfo {
            path: path.to_path_buf(),
            flops_per_row,
            random_node,
            metadata,
            inputs: {
                let initialized: std::collections::HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
                tensors(graph.input.iter().filter(|i| !initialized.contains(i.name.as_str())).cloned().collect())
            },
            outputs: tensors(graph.output),
            opset: model
                .opset_import
                .iter()
                .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
                .map(|o| o.version),
            producer: model.producer_name,
        })
    }

    /// Checks that a declared tensor is float32 of the expected dims: the first a symbolic batch,
    /// the others equal to `dims`. A symbol after the batch is refused: §2.1 fixes those dims by
    /// the metadata, and an engine that plans shapes ahead (tract) cannot solve a symbol for them.
    pub(crate) fn check_tensor(&self, role: &str, name: &str, dims: &[usize]) -> Result<()> {
        let tensor = if role == "input" { self.input(name) } else { self.output(name) };
        // A policy's one input and output are looked for before (§2.2).
        let tensor = tensor.ok_or_else(|| {
            self.error(format!("has no {role} `{name}`; the contract's counterfactual interface (§2.1) needs it"))
        })?;
        let expected = format!(
            "[batch, {}]",
            dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
        );
        if tensor.dtype != "float" {
            return Err(self.error(format!("{role} `{name}` is {}, the contract wants float32", tensor.dtype)));
        }
        let Some(shape) = &tensor.shape else { return Ok(()) };
        let fits = shape.len() == dims.len() + 1
            && matches!(shape[0], Dim::Symbol(_))
            && shape[1..].iter().zip(dims).all(|(d, want)| matches!(d, Dim::Fixed(n) if *n == *want as i64));
        if !fits {
            return Err(self.error(format!(
                "{role} `{name}` has shape {}, where its `ctdg.*` metadata says {expected} (batch symbolic, the rest fixed)",
                tensor.shape_text()
            )));
        }
        Ok(())
    }

    pub(crate) fn error(&self, why: String) -> Error {
        Error::Model { path: self.path.clone(), why }
    }

    pub fn get(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    /// Refuses a graph of an opset before the contract's 17 (§2): operators changed meaning
    /// across opsets (`Squeeze`'s axes moved from an attribute to an input at 13), and the
    /// engines read them as the opsets the contract allows define them.
    pub fn check_opset(&self) -> Result<()> {
        match self.opset {
            Some(version) if version >= MIN_OPSET => Ok(()),
            version => Err(self.error(format!(
                "opset {}: the contract's models are opset {MIN_OPSET} or later (§2); export again with a later one",
                version.map_or("absent".to_string(), |v| v.to_string())
            ))),
        }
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
/// A float32 constant holding NaN is refused too: no trained weight is NaN, and the engines
/// would not agree on what it makes (tract's Tanh and Sigmoid turn a NaN into finite values).
fn check_constants(graph: &pb::GraphProto) -> std::result::Result<(), String> {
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
        if let Some(at) = nan_at(t) {
            return Err(format!("constant `{}` holds NaN (value {at} of {count})", t.name));
        }
    }
    // A float attribute (a Constant's `value_float`, Gemm's `alpha`) is a constant too.
    for node in &graph.node {
        if let Some(a) = node.attribute.iter().find(|a| a.f.is_some_and(f32::is_nan) || a.floats.iter().any(|f| f.is_nan())) {
            return Err(format!("attribute `{}` of node `{}` ({}) holds NaN", a.name, node.output_name(), node.op_type));
        }
    }
    Ok(())
}

/// The first NaN of a float32 constant (the contract's type, §2), as a flat index.
fn nan_at(t: &pb::TensorProto) -> Option<usize> {
    const FLOAT: i32 = 1;
    match t.data_type {
        FLOAT if !t.raw_data.is_empty() => {
            t.raw_data.chunks_exact(4).position(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")).is_nan())
        }
        FLOAT => t.float_data.iter().position(|v| v.is_nan()),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A value of shape [batch, dims...].
    fn value(name: &str, dims: &[i64]) -> pb::ValueInfoProto {
        let batch = pb::Dimension { dim_value: None, dim_param: Some("batch".into()) };
        let dim = std::iter::once(batch).chain(dims.iter().map(|&d| pb::Dimension { dim_value: Some(d), dim_param: None })).collect();
        let shape = Some(pb::TensorShapeProto { dim });
        pb::ValueInfoProto { name: name.into(), r#type: Some(pb::TypeProto { tensor_type: Some(pb::TensorTypeProto { elem_type: 1, shape }) }) }
    }

    fn node(op: &str, input: &str, weight: &str, output: &str) -> pb::NodeProto {
        pb::NodeProto { input: vec![input.into(), weight.into()], output: vec![output.into()], op_type: op.into(), ..Default::default() }
    }

    fn weight(name: &str, dims: &[i64]) -> pb::TensorProto {
        pb::TensorProto { name: name.into(), dims: dims.to_vec(), data_type: 1, ..Default::default() }
    }

    #[test]
    fn flops_count_products_and_convolutions_by_their_declared_shapes() {
        let mut graph = pb::GraphProto {
            node: vec![node("Conv", "x", "k", "y"), node("ConvTranspose", "y", "t", "z"), node("MatMul", "f", "w", "o")],
            initializer: vec![weight("k", &[4, 3, 3, 3]), weight("t", &[4, 2, 2, 2]), weight("w", &[16, 5])],
            input: vec![value("x", &[3, 8, 8])],
            output: vec![value("o", &[5]), value("z", &[2, 9, 9])],
            value_info: vec![value("y", &[4, 8, 8])],
            ..Default::default()
        };
        // Conv: 4 x 8 x 8 outputs of 3 x 3 x 3 each; ConvTranspose: 4 x 8 x 8 inputs of 2 x 2 x 2
        // each; MatMul: 16 x 5.
        assert_eq!(flops_per_row(&graph), 2 * (256 * 27 + 256 * 8 + 16 * 5));
        // Without the convolution's declared output no count is given, rather than a partial one.
        graph.value_info.clear();
        assert_eq!(flops_per_row(&graph), 0);
        // Nor for a damaged file's negative dimension or a count past u64.
        let product = |dims: &[i64]| pb::GraphProto {
            node: vec![node("MatMul", "f", "w", "o")],
            initializer: vec![weight("w", dims)],
            output: vec![value("o", &[5])],
            ..Default::default()
        };
        assert_eq!(flops_per_row(&product(&[16, 5])), 160);
        assert_eq!(flops_per_row(&product(&[-16, 5])), 0);
        assert_eq!(flops_per_row(&product(&[i64::MAX, 4])), 0);
    }

    /// Only the work of a row counts: a product no output reads, or of two constants, is none,
    /// and a MatMul over rows of [T, K] values does T products of a vector.
    #[test]
    fn flops_count_only_the_products_a_row_needs() {
        let graph = |nodes: Vec<pb::NodeProto>, inputs: Vec<pb::ValueInfoProto>| pb::GraphProto {
            node: nodes,
            initializer: vec![weight("w", &[16, 5]), weight("big", &[16, 16384]), weight("c", &[3, 16])],
            input: inputs,
            output: vec![value("o", &[5])],
            ..Default::default()
        };
        let x = || vec![value("x", &[16])];
        assert_eq!(flops_per_row(&graph(vec![node("MatMul", "x", "w", "o"), node("MatMul", "x", "big", "dead")], x())), 160);
        let folded = vec![node("MatMul", "c", "w", "cw"), node("MatMul", "x", "w", "p"), node("Add", "p", "cw", "o")];
        assert_eq!(flops_per_row(&graph(folded, x())), 160);
        assert_eq!(flops_per_row(&graph(vec![node("MatMul", "x", "w", "o")], vec![value("x", &[7, 16])])), 7 * 160);
    }

    #[test]
    fn random_nodes_are_found_and_deterministic_graphs_pass() {
        let graph = |nodes: Vec<pb::NodeProto>| pb::GraphProto { node: nodes, ..Default::default() };
        let dense = vec![node("Gemm", "x", "w", "h"), node("Relu", "h", "", "y")];
        assert_eq!(random_node(&graph(dense.clone())), None);
        let op = |op: &str, inputs: &[&str], domain: &str| pb::NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec!["u".into()],
            op_type: op.into(),
            domain: domain.into(),
            ..Default::default()
        };
        for (extra, why) in [
            (op("RandomNormalLike", &["x"], ""), "`u` (RandomNormalLike): draws at random"),
            (op("Bernoulli", &["x"], "ai.onnx"), "`u` (ai.onnx.Bernoulli): draws at random"),
            (op("Dropout", &["x", "ratio", "training"], ""), "`u` (Dropout): may drop at random (its training_mode input)"),
            (op("Loop", &["n", ""], ""), "`u` (Loop): a subgraph not read here"),
            (op("Relu", &["x"], "com.example"), "`u` (com.example.Relu): an operator of another domain"),
        ] {
            assert_eq!(random_node(&graph([dense.clone(), vec![extra]].concat())).as_deref(), Some(why));
        }
        // Dropout without a training_mode (or with an empty name for it) is the identity.
        assert_eq!(random_node(&graph(vec![op("Dropout", &["x"], ""), op("Dropout", &["x", "", ""], "")])), None);
    }
}
