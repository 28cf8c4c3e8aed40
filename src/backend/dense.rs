//! The dense engine: graphs that are one chain of fully connected layers (the thesis' D3QN and
//! TD3 actor, §5.3.3), run with buffers sized once at load, so a call makes no allocation.
//!
//! An interpreter such as tract pays a fixed cost per node and per call (tensors allocated and
//! reference-counted, shapes checked) that dwarfs the arithmetic of a 30 000 multiply-add policy.
//! [`DenseEngine::lower`] walks the ONNX graph back from the wanted output to its one input and
//! accepts only nodes whose meaning it can state exactly: `Gemm`, `MatMul` with a constant
//! weight, `Relu`, `Tanh`, `Sigmoid`, `Add`/`Sub`/`Mul`/`Div` with a constant, and the
//! `Reshape`/`Flatten`/`Identity` that only relabel a row. Anything else is refused with the
//! reason, and the caller runs tract instead ([`crate::policy::Policy::load`] does).
//!
//! ```no_run
//! use ctdg_infer::backend::{dense::DenseEngine, Engine, Input, Output};
//! use ctdg_infer::onnx::ModelInfo;
//!
//! let info = ModelInfo::read("models/acrobot/cql.onnx".as_ref())?;
//! let mut engine = DenseEngine::lower(&info, "q_values").map_err(ctdg_infer::Error::Usage)?;
//! let state = [0.0f32; 12]; // [1, N_S = 2, D = 6]
//! let mut q = [Output::named("q_values")];
//! engine.run(&[Input { name: "state", shape: &[1, 2, 6], data: &state }], &mut q)?;
//! assert_eq!(q[0].shape, [1, 3]); // one Q-value per torque
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{borrow::Cow, collections::HashMap};

use prost::Message;

use super::{Engine, Input, Output};
use crate::{
    error::{Error, Result},
    onnx::{pb, Dim, ModelInfo},
};

/// One step of the chain, on a row of `width` floats.
#[derive(Debug, Clone)]
enum Step {
    /// `y = x W + b`, W packed into panels of outputs (see [`pack`]), each [in][block], so that
    /// the inner loop runs along contiguous outputs, which the compiler vectorises.
    Dense { weight: Vec<f32>, bias: Vec<f32> },
    Relu,
    Tanh,
    Sigmoid,
    /// `x * scale + shift` per element: `Add`, `Sub`, `Mul`, `Div` by a constant, broadcast at load.
    Affine { scale: Vec<f32>, shift: Vec<f32> },
}

pub struct DenseEngine {
    input: String,
    output: String,
    /// Floats in one input row (N_S × D for a policy).
    in_width: usize,
    /// Dims of one output row.
    out_dims: Vec<usize>,
    steps: Vec<Step>,
    /// The current row and the next layer's, swapped after each dense step.
    row: Vec<f32>,
    next: Vec<f32>,
}

/// The graph's constants by name: initializers and `Constant` nodes, as declared.
pub(super) struct Constants<'a>(HashMap<&'a str, Cow<'a, pb::TensorProto>>);

impl<'a> Constants<'a> {
    pub(super) fn of(graph: &'a pb::GraphProto) -> Constants<'a> {
        let mut constants: HashMap<&str, Cow<pb::TensorProto>> =
            graph.initializer.iter().map(|t| (t.name.as_str(), Cow::Borrowed(t))).collect();
        for node in graph.node.iter().filter(|n| n.op_type == "Constant" && n.is_onnx()) {
            if let (Some(out), Some(t)) = (node.output.first(), constant_of(node)) {
                constants.insert(out, t);
            }
        }
        Constants(constants)
    }

    pub(super) fn has(&self, name: &str) -> bool {
        self.0.contains_key(name)
    }

    /// The constant's dims and float values (float32 only).
    pub(super) fn floats(&self, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
        let t = self.0.get(name)?;
        let dims = t.dims.iter().map(|d| usize::try_from(*d).ok()).collect::<Option<Vec<_>>>()?;
        let values: Vec<f32> = match t.data_type {
            1 if !t.raw_data.is_empty() => {
                t.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
            }
            1 => t.float_data.clone(),
            _ => return None,
        };
        (values.len() == dims.iter().product::<usize>()).then_some((dims, values))
    }

    pub(super) fn ints(&self, name: &str) -> Option<Vec<i64>> {
        let t = self.0.get(name)?;
        match t.data_type {
            7 if !t.raw_data.is_empty() => Some(
                t.raw_data.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes"))).collect(),
            ),
            7 => Some(t.int64_data.clone()),
            _ => None,
        }
    }
}

/// The value of a `Constant` node: its `value` tensor, or a float32 or int64 scalar or list
/// (`value_float`, `value_floats`, `value_int`, `value_ints`); not the string and sparse kinds.
fn constant_of(node: &pb::NodeProto) -> Option<Cow<'_, pb::TensorProto>> {
    let a = node.attribute.first().filter(|_| node.attribute.len() == 1)?;
    let list = |n: usize| vec![n as i64];
    let tensor = match a.name.as_str() {
        "value" => return a.t.as_ref().map(Cow::Borrowed),
        "value_float" => pb::TensorProto { data_type: 1, float_data: vec![a.f?], ..Default::default() },
        "value_floats" => pb::TensorProto { dims: list(a.floats.len()), data_type: 1, float_data: a.floats.clone(), ..Default::default() },
        "value_int" => pb::TensorProto { data_type: 7, int64_data: vec![a.i?], ..Default::default() },
        "value_ints" => pb::TensorProto { dims: list(a.ints.len()), data_type: 7, int64_data: a.ints.clone(), ..Default::default() },
        _ => return None,
    };
    Some(Cow::Owned(tensor))
}

fn attribute<'a>(node: &'a pb::NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    node.attribute.iter().find(|a| a.name == name)
}

/// The graph of `info`'s model, read and decoded again: [`ModelInfo`] keeps none.
pub(super) fn graph(info: &ModelInfo) -> std::result::Result<pb::GraphProto, String> {
    let bytes = std::fs::read(&info.path).map_err(|e| format!("cannot read the model: {e}"))?;
    let model = pb::ModelProto::decode(bytes.as_slice()).map_err(|e| format!("not an ONNX model: {e}"))?;
    model.graph.ok_or_else(|| "the model has no graph".into())
}

/// The dims after the batch of input `name`, declared `shape` (the batch first): all fixed, and
/// none 0, since a row of no values would leave the engines chunking rows of width 0.
pub(super) fn row_dims(name: &str, shape: &[Dim]) -> std::result::Result<Vec<usize>, String> {
    let dims = shape[1..]
        .iter()
        .map(|d| match d {
            Dim::Fixed(n) => usize::try_from(*n).ok(),
            Dim::Symbol(_) => None,
        })
        .collect::<Option<Vec<_>>>()
        .ok_or(format!("input `{name}` has dims after the batch that are not all fixed"))?;
    if dims.contains(&0) {
        return Err(format!("input `{name}` has rows of no values (dims {dims:?} after the batch)"));
    }
    Ok(dims)
}

impl DenseEngine {
    /// Lowers the part of `info`'s graph that computes `output` into a dense chain, or says in
    /// one sentence why it is not one.
    pub fn lower(info: &ModelInfo, output: &str) -> std::result::Result<DenseEngine, String> {
        let graph = graph(info)?;
        let constants = Constants::of(&graph);
        let producer: HashMap<&str, &pb::NodeProto> =
            graph.node.iter().flat_map(|n| n.output.iter().map(move |o| (o.as_str(), n))).collect();
        let inputs: Vec<&pb::ValueInfoProto> =
            graph.input.iter().filter(|i| !constants.0.contains_key(i.name.as_str())).collect();
        let [input] = inputs.as_slice() else {
            return Err(format!("the graph has {} inputs, a dense chain has one", inputs.len()));
        };

        // Back from the output to the input: each node must have exactly one non-constant input.
        let mut chain = Vec::new();
        let mut at = output;
        while at != input.name {
            // A damaged graph may loop back on itself: a chain that needs more nodes than the graph
            // has goes round a cycle.
            if chain.len() == graph.node.len() {
                return Err("the graph has a cycle".into());
            }
            let node = producer.get(at).ok_or_else(|| format!("nothing in the graph computes `{at}`"))?;
            let mut variable = node.input.iter().filter(|i| !i.is_empty() && !constants.has(i));
            let (Some(from), None) = (variable.next(), variable.next()) else {
                return Err(format!("node `{}` ({}) does not take exactly one computed input", at, node.op_type));
            };
            chain.push(*node);
            at = from;
        }
        chain.reverse();

        // Forward: the row's dims after the batch, and the steps.
        let mut dims = match info.input(&input.name).and_then(|t| t.shape.as_ref()) {
            Some(shape) if shape.len() >= 2 => row_dims(&input.name, shape)?,
            _ => return Err("the input is not declared as [batch, ...]".into()),
        };
        let in_width = dims.iter().product();
        let mut steps = Vec::new();
        for node in chain {
            if !node.is_onnx() {
                return Err(format!("node `{}` ({}) is an operator of the domain `{}`, not ONNX's", node.output_name(), node.op_type, node.domain));
            }
            let op = node.op_type.as_str();
            let width: usize = dims.iter().product();
            let constant = |i: usize| node.input.get(i).filter(|n| constants.0.contains_key(n.as_str()));
            match op {
                "Identity" => {}
                "Relu" => steps.push(Step::Relu),
                "Tanh" => steps.push(Step::Tanh),
                "Sigmoid" => steps.push(Step::Sigmoid),
                // Axis 1 (or its negative count from the rank) keeps the batch and flattens the row.
                "Flatten" if [1, -(dims.len() as i64)].contains(&attribute(node, "axis").and_then(|a| a.i).unwrap_or(1)) => {
                    dims = vec![width]
                }
                "Reshape" => {
                    let shape = constant(1).and_then(|n| constants.ints(n)).ok_or("a Reshape without a constant shape")?;
                    // The batch stays -1 (or 0, "copy", unless allowzero), the row becomes one axis.
                    let copy = attribute(node, "allowzero").and_then(|a| a.i).unwrap_or(0) == 0;
                    let keeps_row = match shape.as_slice() {
                        [b, last] => (*b == -1 || (copy && *b == 0)) && (*last == -1 || *last == width as i64),
                        _ => false,
                    };
                    if !keeps_row {
                        return Err(format!("Reshape to {shape:?} does not flatten the row"));
                    }
                    dims = vec![width];
                }
                "Gemm" | "MatMul" => {
                    if dims.len() != 1 {
                        return Err(format!("{op} on a row of dims {dims:?}; a dense chain flattens first"));
                    }
                    let linear = Linear::of(node, &constants, width)?;
                    let n = linear.outputs;
                    let weight = pack(width, n, |i, j| linear.weight[i * n + j]);
                    steps.push(Step::Dense { weight, bias: linear.bias });
                    dims = vec![n];
                }
                "Add" | "Sub" | "Mul" | "Div" => {
                    let (c_at, c) = match (constant(0), constant(1)) {
                        (None, Some(c)) => (1, c),
                        (Some(c), None) => (0, c),
                        _ => return Err(format!("{op} of two computed values")),
                    };
                    let (c_dims, c) = constants.floats(c).ok_or(format!("{op} with a constant that is not float32"))?;
                    let fits = c.len() == 1 || strip_ones(&c_dims) == strip_ones(&dims);
                    let c = if fits { broadcast(&c, width) } else { None }
                        .ok_or(format!("{op} with a constant of dims {c_dims:?} on a row of dims {dims:?}"))?;
                    let (scale, shift) = affine(op, c_at, c)?;
                    steps.push(Step::Affine { scale, shift });
                }
                other => return Err(format!("`{}` is computed by {other}, which a dense chain does not have", node.output_name())),
            }
        }
        let widest = steps
            .iter()
            .filter_map(|s| match s {
                Step::Dense { bias, .. } => Some(bias.len()),
                _ => None,
            })
            .chain([in_width])
            .max()
            .unwrap_or(in_width);
        Ok(DenseEngine {
            input: input.name.clone(),
            output: output.to_string(),
            in_width,
            out_dims: dims,
            steps,
            row: Vec::with_capacity(widest),
            next: Vec::with_capacity(widest),
        })
    }

    /// Runs the chain on one row; the result is left in `self.row`.
    fn forward(&mut self, x: &[f32]) {
        self.row.clear();
        self.row.extend_from_slice(x);
        for step in &self.steps {
            match step {
                Step::Dense { weight, bias } => {
                    dense(&self.row, weight, bias, &mut self.next);
                    std::mem::swap(&mut self.row, &mut self.next);
                }
                Step::Relu => self.row.iter_mut().for_each(|v| *v = relu(*v)),
                Step::Tanh => self.row.iter_mut().for_each(|v| *v = tanh(*v)),
                Step::Sigmoid => self.row.iter_mut().for_each(|v| *v = sigmoid(*v)),
                Step::Affine { scale, shift } => {
                    for ((v, a), b) in self.row.iter_mut().zip(scale).zip(shift) {
                        *v = *v * a + b;
                    }
                }
            }
        }
    }
}

/// ReLU as a select, not a branch (mispredicted half the time), and not `max`, which would turn
/// NaN into 0: a NaN must reach the caller's checks.
#[inline]
pub(super) fn relu(v: f32) -> f32 {
    if v < 0.0 {
        0.0
    } else {
        v
    }
}

#[inline]
pub(super) fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// The instruction sets the kernels are compiled for, narrowest first: a CPU that runs one
/// runs every one before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kernel {
    /// Whatever the build targets, unfused.
    Portable,
    /// AVX2 and FMA: 8 lanes.
    Avx2Fma,
    /// AVX-512F: 16 lanes, twice as many independent sums per block.
    Avx512,
}

impl Kernel {
    /// The widest this CPU runs (the check is made once per process and cached by std). AVX-512F
    /// counts only with AVX2 and FMA beside it: rustc's `avx512f` enables both in the kernels
    /// compiled for it, and std checks each flag on its own.
    pub fn detect() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                if std::arch::is_x86_feature_detected!("avx512f") {
                    return Kernel::Avx512;
                }
                return Kernel::Avx2Fma;
            }
        }
        Kernel::Portable
    }

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Portable => "portable",
            Kernel::Avx2Fma => "avx2+fma",
            Kernel::Avx512 => "avx512f",
        }
    }

    /// Every kernel this CPU runs: what [`BatchedEngine::lower_with`](super::batched::BatchedEngine::lower_with)
    /// checks a kernel it is given against before its unsafe kernels may run, and what tests force.
    pub fn available() -> Vec<Kernel> {
        let widest = Kernel::detect();
        [Kernel::Portable, Kernel::Avx2Fma, Kernel::Avx512].into_iter().filter(|k| *k <= widest).collect()
    }
}

/// `y = b + Σ_i x_i W_i`, W packed by [`pack`], with the widest kernel the CPU has (the
/// portable loop is the same arithmetic, unfused).
fn dense(x: &[f32], weight: &[f32], bias: &[f32], y: &mut Vec<f32>) {
    dense_with(Kernel::detect(), x, weight, bias, y)
}

/// [`dense`] on `kernel`, which the CPU must run ([`Kernel::available`]).
fn dense_with(kernel: Kernel, x: &[f32], weight: &[f32], bias: &[f32], y: &mut Vec<f32>) {
    match kernel {
        // SAFETY (both): `kernel` is one the CPU runs, so it has the features compiled for.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { dense_avx512(x, weight, bias, y) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { dense_avx2_fma(x, weight, bias, y) },
        _ => dense_body::<false, false>(x, weight, bias, y),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
fn dense_avx512(x: &[f32], weight: &[f32], bias: &[f32], y: &mut Vec<f32>) {
    dense_body::<true, true>(x, weight, bias, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn dense_avx2_fma(x: &[f32], weight: &[f32], bias: &[f32], y: &mut Vec<f32>) {
    dense_body::<true, false>(x, weight, bias, y)
}

/// The outputs are summed in blocks held in registers across all inputs, so only W is read in
/// the loop, front to back. Every row of W is read, zero input or not: a ReLU zeroes too few of a
/// policy's inputs for skipping their rows to pay for compacting the nonzero ones, and the whole
/// stream is what the prefetcher keeps ahead of, leaving the call bound by the FMA unit
/// (benches/RESULTS.md, "Policies"). `FUSED` multiplies and adds in one rounding
/// (`mul_add`, one instruction only where FMA is enabled). `WIDE` (16 lanes) keeps twice the
/// sums of the 64- and 32-output blocks, since each then fills half the registers it does on 8
/// lanes, and the FMA latency needs as many chains in flight.
#[inline(always)]
fn dense_body<const FUSED: bool, const WIDE: bool>(x: &[f32], weight: &[f32], bias: &[f32], y: &mut Vec<f32>) {
    y.clear();
    y.extend_from_slice(bias);
    // Panel after panel, as `pack` laid them out.
    let (inputs, mut panel) = (x.len(), weight);
    for (at, b) in panels(y.len()) {
        let (this, rest) = panel.split_at(b.max(8) * inputs);
        panel = rest;
        let y = &mut y[at..at + b];
        match (b, WIDE) {
            (64, false) => block::<64, 1, FUSED>(x, this, y),
            (64, true) => block::<64, 2, FUSED>(x, this, y),
            (32, false) => block::<32, 2, FUSED>(x, this, y),
            (32, true) => block::<32, 4, FUSED>(x, this, y),
            _ => block::<8, 4, FUSED>(x, this, y),
        }
    }
}

/// The output blocks a dense layer of `width` outputs is summed in, as (first output, size):
/// 64 outputs are eight AVX registers, eight independent chains of FMAs, enough to hide the
/// FMA latency; the rest in blocks of 32 and 8, and the last few (a Q-value head's 3) in one
/// block of 8 padded with zero weights, one vector chain instead of a scalar chain per output.
fn panels(width: usize) -> impl Iterator<Item = (usize, usize)> {
    let mut at = 0;
    std::iter::from_fn(move || {
        let b = [64, 32, 8].into_iter().find(|b| width - at >= *b).unwrap_or(width - at);
        at += b;
        (b > 0).then_some((at - b, b))
    })
}

/// W, given as `w(i, j)` for input i and output j, laid out as one [in][max(b, 8)] panel per
/// output block of [`panels`], end to end (a block under 8 padded with zeros), so that summing a
/// block reads its weights in order.
fn pack(inputs: usize, outputs: usize, w: impl Fn(usize, usize) -> f32) -> Vec<f32> {
    let mut packed = Vec::with_capacity(inputs * outputs.next_multiple_of(8));
    for (at, b) in panels(outputs) {
        for i in 0..inputs {
            packed.extend((at..at + b).map(|j| w(i, j)));
            packed.extend(std::iter::repeat_n(0.0, b.max(8) - b));
        }
    }
    packed
}

/// `y += Σ_i x_i panel_i`, for one panel [in][B] whose first `y.len()` columns are real (the
/// rest padding), in `C` sums over inputs i mod C, each B / 8 registers on 8 lanes or B / 16 on
/// 16 (at least one): C times that many chains of FMAs in flight, to hide the FMA's latency (5
/// cycles on Zen 1 and 2, 4 on Zen 3 and later).
#[inline(always)]
fn block<const B: usize, const C: usize, const FUSED: bool>(x: &[f32], panel: &[f32], y: &mut [f32]) {
    let step = |sum: &mut [f32; B], xi: f32, w: &[f32; B]| {
        for (s, wj) in sum.iter_mut().zip(w) {
            *s = if FUSED { xi.mul_add(*wj, *s) } else { *s + xi * wj };
        }
    };
    let (rows, _) = panel.as_chunks::<B>();
    let (x_groups, x_rest) = x.as_chunks::<C>();
    let (row_groups, row_rest) = rows.as_chunks::<C>();
    let mut sums = [[0.0f32; B]; C];
    sums[0][..y.len()].copy_from_slice(y);
    for (xs, ws) in x_groups.iter().zip(row_groups) {
        for c in 0..C {
            step(&mut sums[c], xs[c], &ws[c]);
        }
    }
    for (xi, w) in x_rest.iter().zip(row_rest) {
        step(&mut sums[0], *xi, w);
    }
    let (first, others) = sums.split_first_mut().expect("C > 0");
    for other in others {
        first.iter_mut().zip(other.iter()).for_each(|(s, o)| *s += o);
    }
    y.copy_from_slice(&first[..y.len()]);
}

/// tanh as a 13/6 rational function of x on [-7.9, 7.9] (Eigen's `ptanh_float`; beyond, tanh
/// is ±1 in float32), within 5e-7 of libm's `tanhf` (4 ulp near ±1), which goes through
/// `expm1f` and is a visible part of a TD3 actor's call. NaN stays NaN.
fn tanh(x: f32) -> f32 {
    const ALPHA: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297e-8,
        -8.604_672e-11,
        2.000_188e-13,
        -2.760_768_5e-16,
    ];
    const BETA: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    if x.abs() < 4e-4 {
        return x; // tanh x = x - x³/3 + ...: x³/3 is under half an ulp of x here
    }
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let p = ALPHA.iter().rev().fold(0.0, |acc, a| acc * x2 + a) * x;
    let q = BETA.iter().rev().fold(0.0, |acc, b| acc * x2 + b);
    p / q
}

fn strip_ones(dims: &[usize]) -> &[usize] {
    let first = dims.iter().position(|d| *d != 1).unwrap_or(dims.len());
    &dims[first..]
}

/// A `Gemm` or `MatMul` node with a constant weight, as `y = x W + bias` on rows of `inputs`:
/// the lowering both dense engines share.
pub(super) struct Linear {
    pub(super) outputs: usize,
    /// W [inputs, outputs], row-major, Gemm's alpha applied.
    pub(super) weight: Vec<f32>,
    /// Gemm's C times beta, broadcast to the outputs; zeros without one.
    pub(super) bias: Vec<f32>,
}

impl Linear {
    pub(super) fn of(node: &pb::NodeProto, constants: &Constants, inputs: usize) -> std::result::Result<Linear, String> {
        let op = node.op_type.as_str();
        let get = |name: &str| attribute(node, name);
        if node.input.first().is_some_and(|a| constants.has(a)) {
            return Err(format!("{op} with a constant first operand"));
        }
        if get("transA").and_then(|a| a.i).unwrap_or(0) != 0 {
            return Err("Gemm with transA".into());
        }
        let constant = |i: usize| node.input.get(i).filter(|n| constants.has(n));
        let (w_dims, w) = constant(1).and_then(|n| constants.floats(n)).ok_or(format!("{op} without a constant float weight"))?;
        let trans_b = op == "Gemm" && get("transB").and_then(|a| a.i).unwrap_or(0) != 0;
        let (k, n) = match (w_dims.as_slice(), trans_b) {
            ([k, n], false) => (*k, *n),
            ([n, k], true) => (*k, *n),
            _ => return Err(format!("{op} weight of dims {w_dims:?}")),
        };
        if k != inputs {
            return Err(format!("{op} weight of dims {w_dims:?} on a row of {inputs}"));
        }
        // Rows of no values would leave the batched engine chunking rows of width 0.
        if n == 0 {
            return Err(format!("{op} weight of dims {w_dims:?}: no outputs"));
        }
        let alpha = if op == "Gemm" { get("alpha").and_then(|a| a.f).unwrap_or(1.0) } else { 1.0 };
        let beta = get("beta").and_then(|a| a.f).unwrap_or(1.0);
        let weight = (0..k * n).map(|at| alpha * if trans_b { w[(at % n) * k + at / n] } else { w[at] }).collect();
        let bias = match (op, node.input.get(2).filter(|c| !c.is_empty())) {
            ("Gemm", Some(c)) => {
                let (c_dims, c) = constants.floats(c).ok_or("Gemm with a bias that is not a float constant")?;
                // Broadcast to the row alone: a bias of dims [M, 1] or [M, N] is one per row of
                // the batch, no bias of the layer.
                broadcast_to(&c_dims, &c, &[n])
                    .ok_or(format!("Gemm bias of dims {c_dims:?} for {n} outputs: not one of the row's"))?
                    .into_iter()
                    .map(|v| beta * v)
                    .collect()
            }
            _ => vec![0.0; n],
        };
        Ok(Linear { outputs: n, weight, bias })
    }
}

/// `Add`, `Sub`, `Mul` or `Div` of a computed value and the constant `c` (broadcast to the row)
/// at input `c_at`, as `x * scale + shift` per element.
pub(super) fn affine(op: &str, c_at: usize, c: Vec<f32>) -> std::result::Result<(Vec<f32>, Vec<f32>), String> {
    let width = c.len();
    Ok(match (op, c_at) {
        ("Add", _) => (vec![1.0; width], c),
        ("Mul", _) => (c, vec![0.0; width]),
        ("Sub", 1) => (vec![1.0; width], c.iter().map(|v| -v).collect()),
        ("Sub", _) => (vec![-1.0; width], c),
        ("Div", 1) => (c.iter().map(|v| 1.0 / v).collect(), vec![0.0; width]),
        ("Div", _) => return Err("Div of a constant by a computed value".into()),
        _ => return Err(format!("{op} is not an affine op")),
    })
}

/// A constant of `c_dims` broadcast, as numpy does (aligned on the last axis), to a row of
/// `dims` (the batch excluded: a constant may have one more axis, of 1, for it).
pub(super) fn broadcast_to(c_dims: &[usize], values: &[f32], dims: &[usize]) -> Option<Vec<f32>> {
    let mut c = c_dims;
    while c.len() > dims.len() && c.first() == Some(&1) {
        c = &c[1..];
    }
    if c.len() > dims.len() {
        return None;
    }
    let c: Vec<usize> = std::iter::repeat_n(1, dims.len() - c.len()).chain(c.iter().copied()).collect();
    if c.iter().zip(dims).any(|(c, d)| *c != *d && *c != 1) {
        return None;
    }
    // Row-major strides of the constant, 0 along its broadcast axes.
    let mut strides = vec![0; dims.len()];
    let mut step = 1;
    for a in (0..dims.len()).rev() {
        strides[a] = if c[a] == 1 { 0 } else { step };
        step *= c[a];
    }
    let width: usize = dims.iter().product();
    Some(
        (0..width)
            .map(|flat| {
                let (mut rest, mut at) = (flat, 0);
                for a in (0..dims.len()).rev() {
                    at += (rest % dims[a]) * strides[a];
                    rest /= dims[a];
                }
                values[at]
            })
            .collect(),
    )
}

/// `values` as `width` floats: itself, or one value repeated.
fn broadcast(values: &[f32], width: usize) -> Option<Vec<f32>> {
    match values.len() {
        1 => Some(vec![values[0]; width]),
        n if n == width => Some(values.to_vec()),
        _ => None,
    }
}

pub(super) fn failed(why: String) -> Error {
    Error::Backend { backend: "dense", why }
}

impl Engine for DenseEngine {
    fn name(&self) -> &'static str {
        "dense"
    }

    fn run(&mut self, inputs: &[Input<'_>], outputs: &mut [Output]) -> Result<()> {
        let input = inputs
            .iter()
            .find(|i| i.name == self.input)
            .ok_or_else(|| failed(format!("no value given for graph input `{}`", self.input)))?;
        let rows = input.shape.first().copied().unwrap_or(0);
        if input.shape.iter().product::<usize>() != input.data.len() || rows * self.in_width != input.data.len() {
            return Err(failed(format!(
                "input `{}` of shape {:?} ({} floats): a row has {} floats",
                self.input,
                input.shape,
                input.data.len(),
                self.in_width
            )));
        }
        for output in outputs.iter_mut() {
            if output.name != self.output {
                return Err(failed(format!("this engine computes `{}` only, not `{}`", self.output, output.name)));
            }
            output.shape.clear();
            output.shape.push(rows);
            output.shape.extend_from_slice(&self.out_dims);
            output.data.clear();
        }
        for x in input.data.chunks_exact(self.in_width) {
            self.forward(x);
            for output in outputs.iter_mut() {
                output.data.extend_from_slice(&self.row);
            }
        }
        Ok(())
    }
}

/// Small ONNX graphs built in code, for both dense engines' tests.
#[cfg(test)]
pub(super) mod tests {
    use super::*;
    #[cfg(feature = "tract")]
    use crate::backend::{tract::TractEngine, BackendOptions};

    pub(in crate::backend) fn tensor(name: &str, dims: &[i64], values: &[f32]) -> pb::TensorProto {
        let raw_data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        pb::TensorProto { dims: dims.to_vec(), data_type: 1, name: name.into(), raw_data, ..Default::default() }
    }

    /// An int64 tensor, such as a `Reshape`'s shape or a `Slice`'s starts.
    pub(in crate::backend) fn ints(name: &str, values: &[i64]) -> pb::TensorProto {
        pb::TensorProto { dims: vec![values.len() as i64], data_type: 7, name: name.into(), int64_data: values.to_vec(), ..Default::default() }
    }

    pub(in crate::backend) fn node(op: &str, inputs: &[&str], output: &str, attributes: &[(&str, f32)]) -> pb::NodeProto {
        let attribute = attributes
            .iter()
            .map(|(name, v)| match *name {
                "alpha" | "beta" => pb::AttributeProto { name: name.to_string(), f: Some(*v), r#type: Some(1), ..Default::default() },
                _ => pb::AttributeProto { name: name.to_string(), i: Some(*v as i64), r#type: Some(2), ..Default::default() },
            })
            .collect();
        let input = inputs.iter().map(|s| s.to_string()).collect();
        pb::NodeProto { input, output: vec![output.into()], op_type: op.into(), attribute, ..Default::default() }
    }

    pub(in crate::backend) fn value(name: &str, dims: &[i64]) -> pb::ValueInfoProto {
        let mut dim = vec![pb::Dimension { dim_value: None, dim_param: Some("batch".into()) }];
        dim.extend(dims.iter().map(|d| pb::Dimension { dim_value: Some(*d), dim_param: None }));
        pb::ValueInfoProto {
            name: name.into(),
            r#type: Some(pb::TypeProto {
                tensor_type: Some(pb::TensorTypeProto { elem_type: 1, shape: Some(pb::TensorShapeProto { dim }) }),
            }),
        }
    }

    /// Writes the graph as an ONNX file and reads its info back.
    pub(in crate::backend) fn model(
        dir: &tempfile::TempDir,
        nodes: Vec<pb::NodeProto>,
        initializer: Vec<pb::TensorProto>,
        inputs: Vec<pb::ValueInfoProto>,
        outputs: Vec<pb::ValueInfoProto>,
    ) -> ModelInfo {
        let model = pb::ModelProto {
            ir_version: 8,
            graph: Some(pb::GraphProto { node: nodes, initializer, input: inputs, output: outputs, ..Default::default() }),
            opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
            ..Default::default()
        };
        let path = dir.path().join(format!("m{}.onnx", std::fs::read_dir(dir.path()).unwrap().count()));
        std::fs::write(&path, model.encode_to_vec()).unwrap();
        ModelInfo::read(&path).unwrap()
    }

    /// Pseudo-random values in [-1, 1), some of them exact zeros (at ReLU's kink).
    pub(in crate::backend) fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2_654_435_761) ^ seed) % 1000) as f32 / 500.0 - 1.0)
            .map(|v| if v.abs() < 0.1 { 0.0 } else { v })
            .collect()
    }

    /// Every op the lowering accepts, in one graph, against tract on the same file:
    /// [B, 2, 3] -> Flatten -> Gemm(transB, alpha, beta) -> Relu -> MatMul -> Add -> (c - x) -> / c
    /// -> Tanh -> Reshape -> Gemm -> Sigmoid -> x 2.5 -> [B, 4].
    #[cfg(feature = "tract")]
    #[test]
    fn every_accepted_op_matches_tract() {
        let dir = tempfile::tempdir().unwrap();
        let nodes = vec![
            node("Flatten", &["x"], "f", &[("axis", 1.0)]),
            node("Gemm", &["f", "w1", "b1"], "g1", &[("transB", 1.0), ("alpha", 0.5), ("beta", 2.0)]),
            node("Relu", &["g1"], "r1", &[]),
            node("MatMul", &["r1", "w2"], "m2", &[]),
            node("Add", &["b2", "m2"], "a2", &[]),
            node("Sub", &["c2", "a2"], "s2", &[]),
            node("Div", &["s2", "d2"], "q2", &[]),
            node("Tanh", &["q2"], "t2", &[]),
            node("Reshape", &["t2", "shape"], "v2", &[]),
            node("Gemm", &["v2", "w3", "b3"], "g3", &[]),
            node("Sigmoid", &["g3"], "sg", &[]),
            node("Mul", &["sg", "two"], "y", &[]),
        ];
        let shape = ints("shape", &[-1, 75]);
        let initializer = vec![
            tensor("w1", &[8, 6], &values(48, 1)),
            tensor("b1", &[8], &values(8, 2)),
            // 75 outputs: panels of 64, 8 and 3 padded to 8.
            tensor("w2", &[8, 75], &values(600, 3)),
            tensor("b2", &[1, 75], &values(75, 4)),
            tensor("c2", &[], &[0.25]),
            tensor("d2", &[75], &values(75, 8).iter().map(|v| 1.5 + v).collect::<Vec<_>>()),
            shape,
            tensor("w3", &[75, 4], &values(300, 5)),
            tensor("b3", &[4], &values(4, 6)),
            tensor("two", &[1], &[2.5]),
        ];
        let info = model(&dir, nodes, initializer, vec![value("x", &[2, 3])], vec![value("y", &[4])]);
        let mut dense = DenseEngine::lower(&info, "y").unwrap();
        let mut tract = TractEngine::load(&info, 1, &BackendOptions::default()).unwrap();
        let x = values(3 * 6, 7);
        let input = [Input { name: "x", shape: &[3, 2, 3], data: &x }];
        let (mut got, mut want) = ([Output::named("y")], [Output::named("y")]);
        dense.run(&input, &mut got).unwrap();
        tract.run(&input, &mut want).unwrap();
        assert_eq!(got[0].shape, [3, 4]);
        assert_eq!(got[0].shape, want[0].shape);
        for (g, w) in got[0].data.iter().zip(&want[0].data) {
            assert!((g - w).abs() <= 1e-6 * (1.0 + w.abs()), "dense {g} vs tract {w}");
        }
        // A NaN input stays NaN through ReLU, as it would in tract.
        let mut bad = x.clone();
        bad[0] = f32::NAN;
        dense.run(&[Input { name: "x", shape: &[3, 2, 3], data: &bad }], &mut got).unwrap();
        assert!(got[0].data[..4].iter().all(|v| v.is_nan()), "{:?}", &got[0].data[..4]);
        assert!(got[0].data[4..].iter().all(|v| v.is_finite()));
        // Wrong inputs are refused.
        let err = dense.run(&[Input { name: "x", shape: &[1, 5], data: &x[..5] }], &mut got).unwrap_err();
        assert!(err.to_string().contains("a row has 6 floats"), "{err}");
        let err = dense.run(&input, &mut [Output::named("f")]).unwrap_err();
        assert!(err.to_string().contains("computes `y` only"), "{err}");
    }

    /// An operator of another domain is not ONNX's, whatever its name: both dense engines refuse
    /// it rather than run ONNX's operator of that name.
    #[test]
    fn operators_of_other_domains_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let relu = pb::NodeProto { domain: "com.example".into(), ..node("Relu", &["h"], "y", &[]) };
        let nodes = vec![node("Gemm", &["x", "w", "b"], "h", &[]), relu];
        let initializer = vec![tensor("w", &[3, 4], &values(12, 1)), tensor("b", &[4], &values(4, 2))];
        let info = model(&dir, nodes, initializer, vec![value("x", &[3])], vec![value("y", &[4])]);
        let why = DenseEngine::lower(&info, "y").err().expect("refused");
        assert!(why.contains("node `y` (Relu) is an operator of the domain `com.example`, not ONNX's"), "{why}");
        let why = crate::backend::batched::BatchedEngine::lower(&info, &[], 1).err().expect("refused");
        assert!(why.contains("`y` (Relu): an operator of the domain `com.example`, not ONNX's"), "{why}");
        assert_eq!(info.random_node.as_deref(), Some("`y` (com.example.Relu): an operator of another domain"));
    }

    /// Every kernel this CPU runs, each forced, against the sum in f64: every block size and
    /// chain remainder, since 107 outputs are panels of 64, 32, 8 and a padded 3, and 13 inputs
    /// leave a remainder for the 2 and 4 sums of the 32 and 8 blocks.
    #[test]
    fn every_kernel_agrees_with_the_exact_sum() {
        let (inputs, outputs) = (13, 107);
        let (w, bias, x) = (values(inputs * outputs, 3), values(outputs, 4), values(inputs, 5));
        let packed = pack(inputs, outputs, |i, j| w[i * outputs + j]);
        let kernels = Kernel::available();
        assert!(kernels.contains(&Kernel::Portable) && kernels.contains(&Kernel::detect()));
        for kernel in kernels {
            let mut got = Vec::new();
            dense_with(kernel, &x, &packed, &bias, &mut got);
            for j in 0..outputs {
                let exact = bias[j] as f64 + (0..inputs).map(|i| x[i] as f64 * w[i * outputs + j] as f64).sum::<f64>();
                assert!((got[j] as f64 - exact).abs() <= 1e-5, "{kernel:?}, output {j}: {} vs {exact}", got[j]);
            }
        }
    }

    #[test]
    fn tanh_is_within_5e7_of_libm() {
        let mut worst = 0.0f32;
        for k in -2_000_000..=2_000_000 {
            let x = k as f32 * 5e-6; // [-10, 10]
            worst = worst.max((tanh(x) - x.tanh()).abs());
        }
        assert!(worst <= 5e-7, "max |tanh - tanhf| = {worst}");
        assert!(tanh(f32::NAN).is_nan());
        assert_eq!((tanh(f32::INFINITY), tanh(f32::NEG_INFINITY)), (1.0, -1.0));
    }

    #[test]
    fn graphs_that_are_not_dense_chains_are_refused_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        let w = || tensor("w", &[3, 3], &values(9, 1));
        let refusal = |nodes, initializer, inputs| {
            let info = model(&dir, nodes, initializer, inputs, vec![value("y", &[3])]);
            DenseEngine::lower(&info, "y").err().expect("refused")
        };
        // A residual connection: two computed inputs.
        let why = refusal(
            vec![node("MatMul", &["x", "w"], "h", &[]), node("Add", &["h", "x"], "y", &[])],
            vec![w()],
            vec![value("x", &[3])],
        );
        assert!(why.contains("does not take exactly one computed input"), "{why}");
        // An op outside the chain's vocabulary.
        let why = refusal(vec![node("Softmax", &["x"], "y", &[])], vec![], vec![value("x", &[3])]);
        assert!(why.contains("computed by Softmax"), "{why}");
        // Two graph inputs.
        let why = refusal(
            vec![node("MatMul", &["x", "w"], "y", &[])],
            vec![w()],
            vec![value("x", &[3]), value("z", &[3])],
        );
        assert!(why.contains("2 inputs"), "{why}");
        // Gemm with transA, and a weight whose inner dim is not the row's.
        let why = refusal(vec![node("Gemm", &["x", "w"], "y", &[("transA", 1.0)])], vec![w()], vec![value("x", &[3])]);
        assert!(why.contains("transA"), "{why}");
        let why = refusal(vec![node("MatMul", &["x", "w"], "y", &[])], vec![w()], vec![value("x", &[4])]);
        assert!(why.contains("on a row of 4"), "{why}");
    }

    /// A damaged graph whose nodes read each other is refused, not walked round for ever, by
    /// both engines.
    #[test]
    fn a_cyclic_graph_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let nodes = vec![node("Relu", &["b"], "a", &[]), node("Relu", &["a"], "b", &[])];
        let info = model(&dir, nodes, vec![], vec![value("x", &[3])], vec![value("a", &[3])]);
        let why = DenseEngine::lower(&info, "a").err().expect("refused");
        assert!(why.contains("the graph has a cycle"), "{why}");
        let why = crate::backend::batched::BatchedEngine::lower(&info, &[], 1).err().expect("refused");
        assert!(why.contains("`a` (Relu): no computed input"), "{why}");
    }
}
