//! The batched dense engine: graphs of fully connected layers over several inputs, such as the
//! counterfactual models' MLPs (contract §2.1: the inputs standardised and concatenated, a
//! trunk of `Gemm` + ReLU, heads, the factual frame added back; an ensemble's median by `Min`
//! and `Max`), run on blocks of rows with a packed, cache-blocked matrix product whose
//! microkernels use AVX-512, AVX2 + FMA or portable code ([`Kernel`]), in parallel over
//! blocks of rows on worker threads the engine keeps between runs.
//!
//! [`BatchedEngine::lower`] translates the graph node by node into `Op`s on values laid out
//! as [rows, width], accepting only what it can state exactly: `Gemm`/`MatMul` with a constant
//! weight (over a `Concat`, the weight is split by part, so the concatenation is never
//! copied), `Relu` (fused into the product before it), `Tanh`, `Sigmoid`, `Add`/`Sub`/`Mul`/
//! `Div` with a constant or of two computed values, `Min`/`Max`, `Slice` and `Concat` past the
//! batch axis, and the `Reshape`/`Flatten`/`Unsqueeze`/`Squeeze`/`Identity` that only relabel
//! a row. Anything else is refused with the reason, and tract runs the graph instead.
//! Products of the same value, such as a model's heads, are then merged into one.
//!
//! ```no_run
//! use ctdg_infer::backend::{batched::BatchedEngine, Engine, Input, Output};
//! use ctdg_infer::onnx::ModelInfo;
//!
//! let info = ModelInfo::read("models/acrobot/s-ctdg.onnx".as_ref())?;
//! let mut engine = BatchedEngine::lower(&info, &[], 2).map_err(ctdg_infer::Error::Usage)?;
//! let (state, next, a) = (vec![0.0f32; 4096 * 12], vec![0.0f32; 4096 * 6], vec![0.0f32; 4096 * 3]);
//! let inputs = [
//!     Input { name: "state", shape: &[4096, 2, 6], data: &state },
//!     Input { name: "next_state", shape: &[4096, 6], data: &next },
//!     Input { name: "action", shape: &[4096, 3], data: &a },
//!     Input { name: "cf_action", shape: &[4096, 3], data: &a },
//! ];
//! let mut outputs = [Output::named("cf_next_state"), Output::named("cf_reward")];
//! engine.run(&inputs, &mut outputs)?;
//! assert_eq!(outputs[0].shape, [4096, 6]);
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::collections::HashMap;

use super::{
    dense::{affine, broadcast_to, failed, graph, relu, row_dims, sigmoid, Constants, Kernel, Linear},
    Engine, Input, Output,
};
use crate::{
    error::Result,
    onnx::{pb, ModelInfo},
};

#[derive(Debug, Clone, Copy)]
enum Unary {
    Relu,
    Tanh,
    Sigmoid,
}

#[derive(Debug, Clone, Copy)]
enum Binary {
    Add,
    Sub,
    Mul,
    Div,
    Min,
    Max,
}

/// One step, computing a new value from earlier ones (graph inputs first, then the values of
/// earlier ops, in order).
#[derive(Debug)]
enum Op {
    /// `x * scale + shift`, per column.
    Affine { x: usize, scale: Vec<f32>, shift: Vec<f32> },
    Binary { a: usize, b: usize, op: Binary },
    Unary { x: usize, op: Unary },
    /// The listed columns of `x`, in order (`Slice`).
    Gather { x: usize, columns: Vec<usize> },
    /// Rows of the parts, end to end (`Concat` on the first axis after the batch).
    Concat { parts: Vec<usize> },
    /// `y = [x_1 ... x_p] W + bias`, then ReLU if `relu`: the parts of a concatenation are
    /// gathered where the product packs its operand anyway, so they are never concatenated.
    /// `bias` is padded to whole panels.
    Dense { parts: Vec<usize>, weight: Packed, bias: Vec<f32>, relu: bool },
}

/// A weight [k, n] in panels of `nr` columns, each [k][nr] (the last padded with zeros), the
/// order in which the microkernel reads them. The panels start on a cache line (64 bytes), so
/// that no vector load of a row spans two lines.
#[derive(Debug)]
struct Packed {
    k: usize,
    n: usize,
    nr: usize,
    data: Vec<f32>,
    /// Where the panels start in `data`: its first float on a cache line.
    start: usize,
}

impl Packed {
    fn new(k: usize, n: usize, nr: usize, w: impl Fn(usize, usize) -> f32) -> Packed {
        let mut data = Vec::<f32>::with_capacity(k * n.next_multiple_of(nr) + LINE);
        // The buffer never grows past its capacity, so it never moves and `start` stays true.
        let start = data.as_ptr().align_offset(64).min(LINE);
        data.resize(start, 0.0);
        for panel in 0..n.div_ceil(nr) {
            for i in 0..k {
                data.extend((panel * nr..(panel + 1) * nr).map(|j| if j < n { w(i, j) } else { 0.0 }));
            }
        }
        Packed { k, n, nr, data, start }
    }

    /// W[i][j].
    fn at(&self, i: usize, j: usize) -> f32 {
        self.panel(j / self.nr)[i * self.nr + j % self.nr]
    }

    fn panel(&self, p: usize) -> &[f32] {
        &self.data[self.start + p * self.k * self.nr..self.start + (p + 1) * self.k * self.nr]
    }
}

/// Floats in a cache line.
const LINE: usize = 64 / std::mem::size_of::<f32>();

/// A value as the lowering sees it: which one, and its dims after the batch.
#[derive(Debug, Clone)]
struct Value {
    id: usize,
    dims: Vec<usize>,
}

impl Value {
    fn width(&self) -> usize {
        self.dims.iter().product()
    }
}

/// Rows of one block: the product's microkernel tiles divide it for every kernel, and a
/// block's values (a few hundred KB for 512-wide layers) stay in the core's L2 cache.
const BLOCK_ROWS: usize = 96;

/// Multiply-adds a thread must have for a batch to be split across threads: below them, handing
/// work to a worker costs more than its share of the work saves.
const MIN_MACS_PER_THREAD: usize = 2_000_000;

/// Buffers of one thread, sized at the first run and reused.
#[derive(Default)]
struct Scratch {
    values: Vec<Vec<f32>>,
    /// A block's rows of the product's left operand, packed in groups of `mr`, each [k][mr].
    packed: Vec<f32>,
}

pub struct BatchedEngine {
    kernel: Kernel,
    /// Graph inputs in value order: name and width.
    inputs: Vec<(String, usize)>,
    ops: Vec<Op>,
    /// Width of every value, inputs first.
    widths: Vec<usize>,
    /// Whether each op's value is needed by an output.
    needed: Vec<bool>,
    /// Outputs by name: value and dims after the batch.
    outputs: Vec<(String, Value)>,
    /// Multiply-adds of the needed products for one row.
    macs_per_row: usize,
    scratch: Vec<Scratch>,
    /// The threads that work beside the caller's, kept between runs (a thread started for each
    /// run costs its start, and may share the caller's core for a while after another engine's
    /// threads ran: benches/RESULTS.md), started at the first run that
    /// splits its batch, with the process they belong to: a child forked from it (Python's
    /// `multiprocessing` forks) has none of them, and starts its own.
    workers: Option<(u32, rayon_core::ThreadPool)>,
}

impl BatchedEngine {
    /// Lowers `info`'s graph for `outputs` (all its float outputs if empty), run on `threads`
    /// threads with the widest kernel this CPU has; or says in one sentence why it cannot.
    pub fn lower(info: &ModelInfo, outputs: &[String], threads: usize) -> std::result::Result<BatchedEngine, String> {
        BatchedEngine::lower_with(info, outputs, threads, Kernel::detect())
    }

    /// [`BatchedEngine::lower`] with a given kernel, refused unless the CPU runs it
    /// ([`Kernel::available`]): the unsafe kernels rely on that check.
    pub fn lower_with(
        info: &ModelInfo,
        outputs: &[String],
        threads: usize,
        kernel: Kernel,
    ) -> std::result::Result<BatchedEngine, String> {
        if !Kernel::available().contains(&kernel) {
            return Err(format!("this CPU does not run the {} kernels", kernel.name()));
        }
        let graph = graph(info)?;
        let constants = Constants::of(&graph);
        let mut values: HashMap<&str, Value> = HashMap::new();
        let mut inputs = Vec::new();
        for input in graph.input.iter().filter(|i| !constants.has(&i.name)) {
            let dims = match info.input(&input.name).and_then(|t| t.shape.as_ref()) {
                Some(shape) if !shape.is_empty() => row_dims(&input.name, shape)?,
                _ => return Err(format!("input `{}` is not declared as [batch, ...]", input.name)),
            };
            let value = Value { id: inputs.len(), dims };
            inputs.push((input.name.clone(), value.width()));
            values.insert(&input.name, value);
        }
        // How many nodes and graph outputs read each name: a product's ReLU is fused only where
        // nothing else reads the product (see the `Relu` arm of `Lowering::node`).
        let mut readers: HashMap<&str, usize> = HashMap::new();
        for name in graph.node.iter().flat_map(|n| &n.input).chain(graph.output.iter().map(|o| &o.name)) {
            *readers.entry(name.as_str()).or_default() += 1;
        }
        let mut lowering = Lowering { kernel, constants: &constants, ops: Vec::new(), widths: inputs.iter().map(|i| i.1).collect() };
        // A node that cannot be lowered matters only if a wanted output depends on it (the
        // D3QN's argmax beside its Q-values): its reason is kept, and passed on to its readers.
        let mut refused: HashMap<&str, String> = HashMap::new();
        for node in &graph.node {
            if node.op_type == "Constant" && node.is_onnx() {
                continue;
            }
            let name = node.output_name();
            let why = match node.input.iter().find_map(|i| refused.get(i.as_str())) {
                Some(why) => Err(why.clone()),
                None => lowering.node(node, &values, &readers).map_err(|why| format!("`{name}` ({}): {why}", node.op_type)),
            };
            match why {
                Ok(value) => {
                    values.insert(name, value);
                }
                Err(why) => {
                    refused.insert(name, why);
                }
            }
        }
        let wanted: Vec<&str> = if outputs.is_empty() {
            info.outputs.iter().filter(|t| t.dtype == "float").map(|t| t.name.as_str()).collect()
        } else {
            outputs.iter().map(String::as_str).collect()
        };
        let outputs = wanted
            .iter()
            .map(|name| match (values.get(name), refused.get(name)) {
                (Some(v), _) => Ok((name.to_string(), v.clone())),
                (None, Some(why)) => Err(why.clone()),
                (None, None) => Err(format!("the graph computes no `{name}`")),
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        if outputs.is_empty() {
            return Err("the graph has no float output".into());
        }
        let Lowering { ops, widths, .. } = lowering;
        let n_in = inputs.len();
        let mut outputs = outputs;
        let (ops, widths) = merge_heads(ops, widths, n_in, kernel.tile().1, &mut outputs);
        let needed = needed(&ops, n_in, &outputs);
        let scratch = (0..threads.max(1)).map(|_| Scratch::default()).collect();
        let macs_per_row = ops
            .iter()
            .zip(&needed)
            .map(|(op, needed)| match op {
                Op::Dense { weight, .. } if *needed => weight.k * weight.n,
                _ => 0,
            })
            .sum();
        Ok(BatchedEngine { kernel, inputs, ops, widths, needed, outputs, macs_per_row, scratch, workers: None })
    }

    /// The output width of its matrix products, averaged with their multiply-adds as weights:
    /// how fully they fill the microkernel's tiles (0 for a graph without one).
    pub fn product_width(&self) -> f64 {
        let weighted: f64 = self
            .ops
            .iter()
            .zip(&self.needed)
            .map(|(op, needed)| match op {
                Op::Dense { weight, .. } if *needed => (weight.k * weight.n) as f64 * weight.n as f64,
                _ => 0.0,
            })
            .sum();
        if self.macs_per_row > 0 {
            weighted / self.macs_per_row as f64
        } else {
            0.0
        }
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }
}

/// The state of a lowering: the ops so far and every value's width.
struct Lowering<'a> {
    kernel: Kernel,
    constants: &'a Constants<'a>,
    ops: Vec<Op>,
    widths: Vec<usize>,
}

impl Lowering<'_> {
    fn push(&mut self, op: Op, dims: Vec<usize>) -> Value {
        self.widths.push(dims.iter().product());
        self.ops.push(op);
        Value { id: self.widths.len() - 1, dims }
    }

    /// The op of value `id`, if an op computes it (not a graph input).
    fn op(&mut self, id: usize) -> Option<&mut Op> {
        let n_in = self.widths.len() - self.ops.len();
        id.checked_sub(n_in).and_then(|i| self.ops.get_mut(i))
    }

    /// Lowers one node into an op (or a relabelling of its input) and returns its value.
    fn node(
        &mut self,
        node: &pb::NodeProto,
        values: &HashMap<&str, Value>,
        readers: &HashMap<&str, usize>,
    ) -> std::result::Result<Value, String> {
        let c = self.constants;
        if !node.is_onnx() {
            return Err(format!("an operator of the domain `{}`, not ONNX's", node.domain));
        }
        let op = node.op_type.as_str();
        let attr = |name: &str| node.attribute.iter().find(|a| a.name == name);
        let computed: Vec<&Value> = node.input.iter().filter(|i| !i.is_empty()).filter_map(|i| values.get(i.as_str())).collect();
        let constant = |i: usize| node.input.get(i).filter(|n| c.has(n)).map(String::as_str);
        let first = || computed.first().copied().ok_or("no computed input".to_string());
        // The value's axis `axis` of ONNX's numbering (0 the batch), for ops that leave the batch.
        let axis = |x: &Value, a: i64| -> std::result::Result<usize, String> {
            let rank = x.dims.len() as i64 + 1;
            let a = if a < 0 { a + rank } else { a };
            if a < 1 || a >= rank {
                return Err(format!("axis {a} is the batch or outside a value of rank {rank}"));
            }
            Ok(a as usize - 1)
        };
        match op {
            "Identity" => Ok(first()?.clone()),
            // Axis 1 (or its negative count from the rank) keeps the batch and flattens the row.
            "Flatten" if computed.first().is_some_and(|x| [1, -(x.dims.len() as i64)].contains(&attr("axis").and_then(|a| a.i).unwrap_or(1))) => {
                let x = first()?;
                Ok(Value { id: x.id, dims: vec![x.width()] })
            }
            "Reshape" => {
                let x = first()?;
                let shape = constant(1).and_then(|n| c.ints(n)).ok_or("a Reshape without a constant shape")?;
                let copy = attr("allowzero").and_then(|a| a.i).unwrap_or(0) == 0;
                let (batch, rest) = shape.split_first().ok_or("a Reshape to a scalar")?;
                if !(*batch == -1 || (copy && *batch == 0)) {
                    return Err(format!("Reshape to {shape:?} fixes the batch"));
                }
                // Checked: hostile dims must not wrap round to the row's width.
                let known = rest.iter().filter(|d| **d > 0).try_fold(1i64, |p, d| p.checked_mul(*d));
                let known = known.ok_or(format!("Reshape to {shape:?}: dims too large"))?;
                let dims = rest
                    .iter()
                    .map(|d| match d {
                        -1 if known > 0 && x.width() as i64 % known == 0 => Ok(x.width() / known as usize),
                        d if *d > 0 => Ok(*d as usize),
                        _ => Err(format!("Reshape to {shape:?} on a row of {}", x.width())),
                    })
                    .collect::<std::result::Result<Vec<usize>, String>>()?;
                if dims.iter().try_fold(1usize, |p, d| p.checked_mul(*d)) != Some(x.width()) || rest.iter().filter(|d| **d == -1).count() > 1 {
                    return Err(format!("Reshape to {shape:?} on a row of {}", x.width()));
                }
                Ok(Value { id: x.id, dims })
            }
            "Unsqueeze" | "Squeeze" => {
                let x = first()?;
                let axes = constant(1).and_then(|n| c.ints(n));
                let axes = axes.filter(|a| !a.is_empty()).ok_or(format!("{op} without constant axes"))?;
                let mut dims = x.dims.clone();
                if op == "Unsqueeze" {
                    let rank = (dims.len() + 1 + axes.len()) as i64;
                    let mut axes: Vec<i64> = axes.iter().map(|a| if *a < 0 { a + rank } else { *a }).collect();
                    axes.sort_unstable();
                    for a in axes {
                        if a < 1 || a as usize - 1 > dims.len() {
                            return Err(format!("Unsqueeze at axis {a}"));
                        }
                        dims.insert(a as usize - 1, 1);
                    }
                } else {
                    let mut at: Vec<usize> = axes.iter().map(|a| axis(x, *a)).collect::<std::result::Result<_, _>>()?;
                    at.sort_unstable();
                    for a in at.into_iter().rev() {
                        if dims[a] != 1 {
                            return Err(format!("Squeeze of an axis of {}", dims[a]));
                        }
                        dims.remove(a);
                    }
                }
                Ok(Value { id: x.id, dims })
            }
            "Slice" => {
                let x = first()?;
                let get = |i: usize| constant(i).and_then(|n| c.ints(n));
                let (starts, ends) = (get(1).ok_or("non-constant starts")?, get(2).ok_or("non-constant ends")?);
                // `axes` and `steps` are optional: absent or named "", else a constant.
                let optional = |i: usize, what: &str| match node.input.get(i).filter(|n| !n.is_empty()) {
                    None => Ok(None),
                    Some(_) => get(i).map(Some).ok_or(format!("non-constant {what}")),
                };
                let axes = optional(3, "axes")?.unwrap_or_else(|| (0..starts.len() as i64).collect());
                if optional(4, "steps")?.is_some_and(|s| s.iter().any(|s| *s != 1)) {
                    return Err("a Slice with a step other than 1".into());
                }
                // Per axis of the row, the kept range.
                let mut ranges: Vec<std::ops::Range<usize>> = x.dims.iter().map(|d| 0..*d).collect();
                for ((a, s), e) in axes.iter().zip(&starts).zip(&ends) {
                    let a = axis(x, *a)?;
                    let d = x.dims[a] as i64;
                    let clamp = |v: i64| (if v < 0 { v + d } else { v }).clamp(0, d) as usize;
                    ranges[a] = clamp(*s)..clamp(*e).max(clamp(*s));
                }
                let dims: Vec<usize> = ranges.iter().map(|r| r.len()).collect();
                // The kernels chunk rows by their width, which must not be 0.
                if dims.contains(&0) {
                    return Err(format!("a Slice that keeps nothing (dims {dims:?} of {:?})", x.dims));
                }
                // Row-major columns of the kept block.
                let mut columns = vec![0usize];
                for (r, d) in ranges.iter().zip(&x.dims) {
                    columns = columns.iter().flat_map(|base| r.clone().map(move |i| base * d + i)).collect();
                }
                if columns.iter().copied().eq(0..x.width()) {
                    return Ok(x.clone());
                }
                Ok(self.push(Op::Gather { x: x.id, columns }, dims))
            }
            "Concat" => {
                let parts: Vec<&Value> = node.input.iter().map(|i| values.get(i.as_str()).ok_or("a constant part")).collect::<std::result::Result<_, _>>()?;
                let a = axis(parts.first().ok_or("no parts")?, attr("axis").and_then(|a| a.i).unwrap_or(0))?;
                // On the first axis after the batch, rows are the parts' rows end to end.
                if a != 0 || parts.iter().any(|p| p.dims.len() != parts[0].dims.len() || p.dims[1..] != parts[0].dims[1..]) {
                    return Err("a Concat other than of rows along the first axis after the batch".into());
                }
                let mut dims = parts[0].dims.clone();
                dims[0] = parts.iter().map(|p| p.dims[0]).sum();
                Ok(self.push(Op::Concat { parts: parts.iter().map(|p| p.id).collect() }, dims))
            }
            "Gemm" | "MatMul" => {
                let x = first()?;
                if x.dims.len() != 1 {
                    return Err(format!("{op} of a value of dims {:?}", x.dims));
                }
                let Linear { outputs: n, weight: w, bias } = Linear::of(node, c, x.width())?;
                // Over a concatenation: its parts, gathered by the product itself.
                let parts = match self.op(x.id) {
                    Some(Op::Concat { parts }) => parts.clone(),
                    _ => vec![x.id],
                };
                let nr = self.kernel.tile().1;
                let weight = Packed::new(x.width(), n, nr, |i, j| w[i * n + j]);
                let mut bias = bias;
                bias.resize(n.next_multiple_of(nr), 0.0);
                Ok(self.push(Op::Dense { parts, weight, bias, relu: false }, vec![n]))
            }
            "Relu" | "Tanh" | "Sigmoid" => {
                let x = first()?;
                // Fused only where the ReLU is the one reader of the product's value under any
                // name: its input is the only name the value has so far (a relabelling such as
                // Flatten or Identity gives it another, whose readers would get the ReLU too), and
                // that name has no other reader (a relabelling still to come would be one).
                let input = node.input.first().map(String::as_str);
                let alone = input.is_some_and(|i| readers.get(i) == Some(&1) && values.iter().all(|(n, v)| v.id != x.id || *n == i));
                if let (true, "Relu", Some(Op::Dense { relu, .. })) = (alone, op, self.op(x.id)) {
                    if !*relu {
                        *relu = true;
                        return Ok(x.clone());
                    }
                }
                let op = match op {
                    "Relu" => Unary::Relu,
                    "Tanh" => Unary::Tanh,
                    _ => Unary::Sigmoid,
                };
                Ok(self.push(Op::Unary { x: x.id, op }, x.dims.clone()))
            }
            "Add" | "Sub" | "Mul" | "Div" | "Min" | "Max" => {
                let binary = match op {
                    "Add" => Binary::Add,
                    "Sub" => Binary::Sub,
                    "Mul" => Binary::Mul,
                    "Div" => Binary::Div,
                    "Min" => Binary::Min,
                    _ => Binary::Max,
                };
                match (computed.as_slice(), node.input.len()) {
                    ([a, b], 2) => {
                        if a.dims != b.dims {
                            return Err(format!("{op} of values of dims {:?} and {:?}", a.dims, b.dims));
                        }
                        Ok(self.push(Op::Binary { a: a.id, b: b.id, op: binary }, a.dims.clone()))
                    }
                    ([x], 2) if !matches!(binary, Binary::Min | Binary::Max) => {
                        let (at, name) = match (constant(0), constant(1)) {
                            (None, Some(n)) => (1, n),
                            (Some(n), None) => (0, n),
                            _ => return Err("a constant that is not float32".into()),
                        };
                        let (c_dims, values) = c.floats(name).ok_or("a constant that is not float32")?;
                        let v = broadcast_to(&c_dims, &values, &x.dims)
                            .ok_or(format!("a constant of dims {c_dims:?} on a value of dims {:?}", x.dims))?;
                        let (scale, shift) = affine(op, at, v)?;
                        Ok(self.push(Op::Affine { x: x.id, scale, shift }, x.dims.clone()))
                    }
                    _ => Err(format!("{op} of {} inputs, {} computed", node.input.len(), computed.len())),
                }
            }
            other => Err(format!("{other} is not an op this engine has")),
        }
    }
}

/// Which ops the outputs need, back from them: only those are computed.
fn needed(ops: &[Op], n_in: usize, outputs: &[(String, Value)]) -> Vec<bool> {
    let mut needed = vec![false; ops.len()];
    let mut stack: Vec<usize> = outputs.iter().map(|(_, v)| v.id).collect();
    while let Some(id) = stack.pop() {
        if id < n_in || needed[id - n_in] {
            continue;
        }
        needed[id - n_in] = true;
        stack.extend(ops[id - n_in].reads());
    }
    needed
}

/// Products of the same parts merged into one, of which each takes its columns (a `Gather`):
/// the heads of a counterfactual model (the next state's and the reward's, read off the same
/// trunk) are a few columns each, and would each fill whole panels of `nr` columns of the
/// microkernel's tile. Merged only where that takes fewer panels, and only products the
/// outputs need. Each column's sum is computed as before, so the outputs do not change.
fn merge_heads(ops: Vec<Op>, widths: Vec<usize>, n_in: usize, nr: usize, outputs: &mut [(String, Value)]) -> (Vec<Op>, Vec<usize>) {
    let needed = needed(&ops, n_in, outputs);
    // The needed products, grouped by what they read.
    let reads = |i: usize| match &ops[i] {
        Op::Dense { parts, relu, .. } if needed[i] => Some((parts, *relu)),
        _ => None,
    };
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for i in 0..ops.len() {
        let Some(these) = reads(i) else { continue };
        match groups.iter_mut().find(|g| reads(g[0]) == Some(these)) {
            Some(group) => group.push(i),
            None => groups.push(vec![i]),
        }
    }
    let n = |i: usize| widths[n_in + i];
    let merged: Vec<Vec<usize>> = groups
        .into_iter()
        .filter(|m| m.iter().map(|&i| n(i).div_ceil(nr)).sum::<usize>() > m.iter().map(|&i| n(i)).sum::<usize>().div_ceil(nr))
        .collect();
    if merged.is_empty() {
        return (ops, widths);
    }
    // The ops again in order, each merged product where its first member was, and a Gather
    // of its columns for every member.
    let (mut new_ops, mut new_widths) = (Vec::with_capacity(ops.len() + merged.len()), widths[..n_in].to_vec());
    let mut id_of: Vec<usize> = (0..n_in).collect();
    let mut product_of: Vec<Option<(usize, usize)>> = vec![None; ops.len()];
    let mut ops: Vec<Option<Op>> = ops.into_iter().map(Some).collect();
    for i in 0..ops.len() {
        if let Some(group) = merged.iter().find(|m| m[0] == i) {
            let members: Vec<Op> = group.iter().map(|&m| ops[m].take().expect("each op is taken once")).collect();
            let Some(Op::Dense { parts, relu, .. }) = members.first() else { unreachable!("products were grouped") };
            let (parts, relu) = (parts.iter().map(|&p| id_of[p]).collect(), *relu);
            let heads: Vec<(&Packed, &[f32])> = members
                .iter()
                .map(|op| match op {
                    Op::Dense { weight, bias, .. } => (weight, &bias[..weight.n]),
                    _ => unreachable!("products were grouped"),
                })
                .collect();
            let k = heads[0].0.k;
            let columns: Vec<(usize, usize)> = heads.iter().enumerate().flat_map(|(h, (w, _))| (0..w.n).map(move |j| (h, j))).collect();
            let weight = Packed::new(k, columns.len(), nr, |i, c| heads[columns[c].0].0.at(i, columns[c].1));
            let mut bias: Vec<f32> = heads.iter().flat_map(|(_, b)| b.iter().copied()).collect();
            bias.resize(columns.len().next_multiple_of(nr), 0.0);
            new_widths.push(columns.len());
            new_ops.push(Op::Dense { parts, weight, bias, relu });
            let mut from = 0;
            for &m in group {
                product_of[m] = Some((new_widths.len() - 1, from));
                from += n(m);
            }
        }
        let op = match product_of[i] {
            Some((product, from)) => Op::Gather { x: product, columns: (from..from + n(i)).collect() },
            None => ops[i].take().expect("each op is taken once").remapped(&id_of),
        };
        new_widths.push(n(i));
        new_ops.push(op);
        id_of.push(new_widths.len() - 1);
    }
    for (_, value) in outputs.iter_mut() {
        value.id = id_of[value.id];
    }
    (new_ops, new_widths)
}

impl Op {
    /// The values it reads.
    fn reads(&self) -> Vec<usize> {
        match self {
            Op::Affine { x, .. } | Op::Unary { x, .. } | Op::Gather { x, .. } => vec![*x],
            Op::Binary { a, b, .. } => vec![*a, *b],
            Op::Concat { parts } | Op::Dense { parts, .. } => parts.clone(),
        }
    }

    /// The op reading `id_of[v]` wherever it read value `v`.
    fn remapped(mut self, id_of: &[usize]) -> Op {
        match &mut self {
            Op::Affine { x, .. } | Op::Unary { x, .. } | Op::Gather { x, .. } => *x = id_of[*x],
            Op::Binary { a, b, .. } => (*a, *b) = (id_of[*a], id_of[*b]),
            Op::Concat { parts } | Op::Dense { parts, .. } => parts.iter_mut().for_each(|p| *p = id_of[*p]),
        }
        self
    }
}

impl Kernel {
    /// The product's microkernel tile: (rows, columns) of outputs held in registers.
    fn tile(self) -> (usize, usize) {
        match self {
            Kernel::Avx512 => (12, 32),
            Kernel::Avx2Fma => (6, 16),
            Kernel::Portable => (4, 16),
        }
    }
}

/// Rows of the inner dimension a weight panel is cut into when it has more: a panel's slice of
/// `KC` rows (32 KiB of floats at the AVX-512 tile's 32 columns) stays in a core's 48 KiB L1
/// cache while every group of a block's rows is multiplied by it.
const KC: usize = 256;

/// `c[rows, n] = relu?([a_1 ... a_p] · W + bias)`, the parts [rows, k_p] side by side. The
/// block's rows are packed first, in groups of the microkernel's `mr` (gathering the parts, so
/// they are never concatenated); then each panel of W, a slice of at most [`KC`] of its rows at
/// a time, is multiplied by every group while it is in L1, the groups' sums carried in `c`
/// from one slice to the next (the loop order of BLIS's kernels). `c` holds whole groups of
/// rows (`rows` rounded up to `mr`: the rows past `rows` are scratch). A layer whose width is
/// not whole panels (a head of a few outputs) keeps each group's sums in registers across all
/// of k instead, its last panel's tile stored through a scratch tile.
#[allow(clippy::too_many_arguments)]
fn product(kernel: Kernel, parts: &[(&[f32], usize)], rows: usize, w: &Packed, bias: &[f32], relu: bool, c: &mut [f32], packed: &mut Vec<f32>) {
    let (mr, nr) = kernel.tile();
    let (k, n) = (w.k, w.n);
    let groups = rows.div_ceil(mr);
    // Group g's rows of the batch: mr, but for the last group.
    let in_group = |g: usize| mr.min(rows - g * mr);
    // Every value is written below (the last group's missing rows as zeros), so the buffer is
    // only resized, not cleared.
    packed.resize(groups * k * mr, 0.0);
    for (g, group) in packed.chunks_exact_mut(k * mr).enumerate() {
        let mut columns = &mut group[..];
        for (a, width) in parts {
            let (these, rest) = columns.split_at_mut(width * mr);
            pack(kernel, &a[g * mr * width..(g * mr + in_group(g)) * width], *width, these);
            columns = rest;
        }
    }
    if n.is_multiple_of(nr) {
        // The slices in the order they are multiplied: panel by panel within a slice of k.
        let panels = n / nr;
        let slices = k.div_ceil(KC) * panels;
        let slice = |s: usize| {
            let (k0, p) = ((s / panels) * KC, s % panels);
            (k0, p, &w.panel(p)[k0 * nr..(k0 + KC.min(k - k0)) * nr])
        };
        for s in 0..slices {
            let (k0, p, this) = slice(s);
            let kk = this.len() / nr;
            // The next slice is fetched into L2 while this one is multiplied, a share per group:
            // a layer's weights (1 MB at 512 × 512) outgrow the L2 of most cores, and the first
            // group would otherwise wait on L3 for every line of every slice.
            let next = if s + 1 < slices { slice(s + 1).2 } else { &[] };
            for (g, group) in packed.chunks_exact(k * mr).enumerate() {
                let fetch = share(next, groups, g);
                let tile = Tile { rows: in_group(g), bias: &bias[p * nr..(p + 1) * nr], relu, first: k0 == 0, last: k0 + kk == k, fetch };
                microkernel(kernel, kk, &group[k0 * mr..], this, &mut c[g * mr * n + p * nr..], n, tile);
            }
        }
        return;
    }
    let mut edge = [0.0f32; 12 * 32];
    for (g, group) in packed.chunks_exact(k * mr).enumerate() {
        for p in 0..n.div_ceil(nr) {
            let cols = nr.min(n - p * nr);
            let tile = Tile { rows: in_group(g), bias: &bias[p * nr..(p + 1) * nr], relu, first: true, last: true, fetch: &[] };
            if cols == nr {
                microkernel(kernel, k, group, w.panel(p), &mut c[g * mr * n + p * nr..], n, tile);
            } else {
                microkernel(kernel, k, group, w.panel(p), &mut edge, nr, tile);
                for r in 0..in_group(g) {
                    let at = (g * mr + r) * n + p * nr;
                    c[at..at + cols].copy_from_slice(&edge[r * nr..r * nr + cols]);
                }
            }
        }
    }
}

/// One part's rows of a group, `rows_of` [rows, width], packed as `columns` [width][mr]: a
/// column of the group's rows at a time, and past the last row zeros.
fn pack(kernel: Kernel, rows_of: &[f32], width: usize, columns: &mut [f32]) {
    let mr = kernel.tile().0;
    assert!(columns.len() == width * mr && rows_of.len() <= width * mr && rows_of.len().is_multiple_of(width.max(1)));
    match kernel {
        // SAFETY (both): the engine's kernel is one the CPU runs, and the slices are as asserted.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { tiles::pack_avx512(rows_of, width, columns) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { tiles::pack_avx2(rows_of, width, columns) },
        _ => pack_columns(rows_of, width, 0, mr, columns),
    }
}

/// [`pack`]'s columns from `from` on, one value at a time.
fn pack_columns(rows_of: &[f32], width: usize, from: usize, mr: usize, columns: &mut [f32]) {
    for (i, column) in columns.chunks_exact_mut(mr).enumerate().skip(from) {
        for (r, value) in column.iter_mut().enumerate() {
            *value = rows_of.get(r * width + i).copied().unwrap_or(0.0);
        }
    }
}

/// Group `g`'s part of `next` when `groups` share the fetching of it: whole cache lines, in
/// order, together all of `next` once.
fn share(next: &[f32], groups: usize, g: usize) -> &[f32] {
    let each = next.len().div_ceil(groups).next_multiple_of(LINE);
    next.get(g * each..next.len().min((g + 1) * each)).unwrap_or(&[])
}

/// Where a tile's sums start and what is added to them before they are stored.
#[derive(Clone, Copy)]
struct Tile<'a> {
    /// The group's rows that hold rows of the batch (1 to `mr`): only they are computed and
    /// stored, so a run of one row does the work of one row, not of a whole group.
    rows: usize,
    /// The tile's `nr` columns of the bias.
    bias: &'a [f32],
    relu: bool,
    /// The first slice of k: the sums start at zero, not at what `c` holds.
    first: bool,
    /// The last slice of k: the bias and the ReLU are applied on the store.
    last: bool,
    /// Weights to bring into L2 while the tile is computed, a cache line at a time spread over
    /// its steps of k (none by the portable kernel).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    fetch: &'a [f32],
}

/// One tile: `c[r * ldc + j] = relu?(c? + Σ_i group[i][r] · panel[i][j] + bias?[j])` for the
/// kernel's nr columns and the tile's rows, over `k` rows of the panel; `c` holds those rows.
/// Each row's sums are the same whatever the rows beside it, so a row's outputs do not depend
/// on the batch it came in.
fn microkernel(kernel: Kernel, k: usize, group: &[f32], panel: &[f32], c: &mut [f32], ldc: usize, tile: Tile) {
    let (mr, nr) = kernel.tile();
    assert!((1..=mr).contains(&tile.rows));
    assert!(group.len() >= k * mr && panel.len() >= k * nr && tile.bias.len() >= nr && c.len() >= (tile.rows - 1) * ldc + nr);
    /// The kernel instance for the tile's rows, a constant in each, so that its sums stay in
    /// registers.
    macro_rules! by_rows {
        ($kernel:ident: $($m:literal)*) => {
            match tile.rows {
                $($m => tiles::$kernel::<$m>(k, group, panel, c, ldc, tile),)*
                _ => unreachable!("asserted above"),
            }
        };
    }
    match kernel {
        // SAFETY (both): the engine's kernel is one the CPU runs ([`Kernel::available`]), and
        // every slice holds what the kernel reads or writes, as asserted above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { by_rows!(avx512: 1 2 3 4 5 6 7 8 9 10 11 12) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { by_rows!(avx2: 1 2 3 4 5 6) },
        _ => tiles::portable(k, group, panel, c, ldc, tile),
    }
}

/// The microkernels. Each holds its tile's sums in registers across the whole inner dimension
/// (up to 12 × 2 and 6 × 2 vector registers, `M` rows of a group packed for `MR`), reading one
/// broadcast value of the group and the panel's row per step, which keeps both FMA units busy
/// at every width. Bounds are the caller's ([`microkernel`] asserts them).
mod tiles {
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::*;

    use super::{Tile, LINE};

    /// [`super::pack`] for the AVX-512 kernel's groups of 12 rows: 16 columns at a time, the
    /// rows read as vectors and transposed in registers (a 16 × 16 transpose, its last four
    /// rows zeros), each column's 12 values stored at once; the last `width % 16` columns one
    /// value at a time.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn pack_avx512(rows_of: &[f32], width: usize, columns: &mut [f32]) {
        const MR: usize = 12;
        let rows = rows_of.len() / width.max(1);
        let (a, out) = (rows_of.as_ptr(), columns.as_mut_ptr());
        // Rows past `rows` (and the transpose's four past the group's) are never loaded: zeros.
        let mut r = [_mm512_setzero_ps(); 16];
        let whole = width / 16 * 16;
        for i in (0..whole).step_by(16) {
            for (row, v) in r.iter_mut().enumerate().take(rows) {
                // SAFETY (all in this function): in bounds, as `pack` asserts.
                *v = unsafe { _mm512_loadu_ps(a.add(row * width + i)) };
            }
            // Within each 128-bit lane L, u[4q + j] holds rows 4q..4q + 4 of column 4L + j.
            let mut t = [_mm512_setzero_ps(); 16];
            for p in 0..8 {
                t[2 * p] = _mm512_unpacklo_ps(r[2 * p], r[2 * p + 1]);
                t[2 * p + 1] = _mm512_unpackhi_ps(r[2 * p], r[2 * p + 1]);
            }
            let mut u = [_mm512_setzero_ps(); 16];
            for q in 0..4 {
                u[4 * q] = _mm512_shuffle_ps::<0x44>(t[4 * q], t[4 * q + 2]);
                u[4 * q + 1] = _mm512_shuffle_ps::<0xEE>(t[4 * q], t[4 * q + 2]);
                u[4 * q + 2] = _mm512_shuffle_ps::<0x44>(t[4 * q + 1], t[4 * q + 3]);
                u[4 * q + 3] = _mm512_shuffle_ps::<0xEE>(t[4 * q + 1], t[4 * q + 3]);
            }
            // Column 4L + j gathers lane L of u[j], u[4 + j], u[8 + j], u[12 + j].
            for j in 0..4 {
                let low = (_mm512_shuffle_f32x4::<0x44>(u[j], u[4 + j]), _mm512_shuffle_f32x4::<0x44>(u[8 + j], u[12 + j]));
                let high = (_mm512_shuffle_f32x4::<0xEE>(u[j], u[4 + j]), _mm512_shuffle_f32x4::<0xEE>(u[8 + j], u[12 + j]));
                let column = [
                    _mm512_shuffle_f32x4::<0x88>(low.0, low.1),
                    _mm512_shuffle_f32x4::<0xDD>(low.0, low.1),
                    _mm512_shuffle_f32x4::<0x88>(high.0, high.1),
                    _mm512_shuffle_f32x4::<0xDD>(high.0, high.1),
                ];
                for (l, v) in column.into_iter().enumerate() {
                    unsafe { _mm512_mask_storeu_ps(out.add((i + 4 * l + j) * MR), 0x0FFF, v) };
                }
            }
        }
        super::pack_columns(rows_of, width, whole, MR, columns);
    }

    /// [`super::pack`] for the AVX2 kernel's groups of 6 rows, as [`pack_avx512`] does with 8
    /// columns at a time (an 8 × 8 transpose, its last two rows zeros).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn pack_avx2(rows_of: &[f32], width: usize, columns: &mut [f32]) {
        const MR: usize = 6;
        let rows = rows_of.len() / width.max(1);
        let (a, out) = (rows_of.as_ptr(), columns.as_mut_ptr());
        let first_six = _mm256_setr_epi32(-1, -1, -1, -1, -1, -1, 0, 0);
        let mut r = [_mm256_setzero_ps(); 8];
        let whole = width / 8 * 8;
        for i in (0..whole).step_by(8) {
            for (row, v) in r.iter_mut().enumerate().take(rows) {
                // SAFETY (all in this function): in bounds, as `pack` asserts.
                *v = unsafe { _mm256_loadu_ps(a.add(row * width + i)) };
            }
            // Within each 128-bit lane L, u[4q + j] holds rows 4q..4q + 4 of column 4L + j.
            let mut t = [_mm256_setzero_ps(); 8];
            for p in 0..4 {
                t[2 * p] = _mm256_unpacklo_ps(r[2 * p], r[2 * p + 1]);
                t[2 * p + 1] = _mm256_unpackhi_ps(r[2 * p], r[2 * p + 1]);
            }
            let mut u = [_mm256_setzero_ps(); 8];
            for q in 0..2 {
                u[4 * q] = _mm256_shuffle_ps::<0x44>(t[4 * q], t[4 * q + 2]);
                u[4 * q + 1] = _mm256_shuffle_ps::<0xEE>(t[4 * q], t[4 * q + 2]);
                u[4 * q + 2] = _mm256_shuffle_ps::<0x44>(t[4 * q + 1], t[4 * q + 3]);
                u[4 * q + 3] = _mm256_shuffle_ps::<0xEE>(t[4 * q + 1], t[4 * q + 3]);
            }
            // Column 4L + j is lane L of u[j] and of u[4 + j].
            for j in 0..4 {
                let column = [_mm256_permute2f128_ps::<0x20>(u[j], u[4 + j]), _mm256_permute2f128_ps::<0x31>(u[j], u[4 + j])];
                for (l, v) in column.into_iter().enumerate() {
                    unsafe { _mm256_maskstore_ps(out.add((i + 4 * l + j) * MR), first_six, v) };
                }
            }
        }
        super::pack_columns(rows_of, width, whole, MR, columns);
    }

    /// A tile's [`Tile::fetch`]: one line every `every` steps of k, so that the last is asked
    /// for by the end of the tile and none of them crowd its loads.
    #[cfg(target_arch = "x86_64")]
    struct Fetch<'a> {
        lines: std::slice::ChunksExact<'a, f32>,
        every: usize,
        wait: usize,
    }

    #[cfg(target_arch = "x86_64")]
    impl<'a> Fetch<'a> {
        fn new(fetch: &'a [f32], k: usize) -> Fetch<'a> {
            let every = (k / fetch.len().div_ceil(LINE).max(1)).max(1);
            Fetch { lines: fetch.chunks_exact(LINE), every, wait: 0 }
        }

        #[inline(always)]
        fn step(&mut self) {
            if self.wait == 0 {
                self.wait = self.every;
                if let Some(line) = self.lines.next() {
                    // SAFETY: a prefetch reads nothing; the address is of a live slice.
                    unsafe { _mm_prefetch::<_MM_HINT_T1>(line.as_ptr().cast()) };
                }
            }
            self.wait -= 1;
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512<const M: usize>(k: usize, group: &[f32], panel: &[f32], c: &mut [f32], ldc: usize, tile: Tile) {
        const MR: usize = 12;
        let (a, b, c) = (group.as_ptr(), panel.as_ptr(), c.as_mut_ptr());
        let mut sums = [[_mm512_setzero_ps(); 2]; M];
        if !tile.first {
            for (r, s) in sums.iter_mut().enumerate() {
                // SAFETY (all in this function): in bounds, as the caller asserts.
                unsafe { *s = [_mm512_loadu_ps(c.add(r * ldc)), _mm512_loadu_ps(c.add(r * ldc + 16))] };
            }
        }
        let mut fetch = Fetch::new(tile.fetch, k);
        for i in 0..k {
            fetch.step();
            let (b0, b1) = unsafe { (_mm512_loadu_ps(b.add(i * 32)), _mm512_loadu_ps(b.add(i * 32 + 16))) };
            for (r, s) in sums.iter_mut().enumerate() {
                let a = _mm512_set1_ps(unsafe { *a.add(i * MR + r) });
                s[0] = _mm512_fmadd_ps(a, b0, s[0]);
                s[1] = _mm512_fmadd_ps(a, b1, s[1]);
            }
        }
        let bias = unsafe { [_mm512_loadu_ps(tile.bias.as_ptr()), _mm512_loadu_ps(tile.bias.as_ptr().add(16))] };
        let zero = _mm512_setzero_ps();
        for (r, s) in sums.iter().enumerate() {
            for h in 0..2 {
                if !tile.last {
                    unsafe { _mm512_storeu_ps(c.add(r * ldc + h * 16), s[h]) };
                    continue;
                }
                let mut v = _mm512_add_ps(s[h], bias[h]);
                if tile.relu {
                    // Zero where v < 0 only, so that NaN stays NaN.
                    v = _mm512_mask_mov_ps(v, _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, zero), zero);
                }
                unsafe { _mm512_storeu_ps(c.add(r * ldc + h * 16), v) };
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2<const M: usize>(k: usize, group: &[f32], panel: &[f32], c: &mut [f32], ldc: usize, tile: Tile) {
        const MR: usize = 6;
        let (a, b, c) = (group.as_ptr(), panel.as_ptr(), c.as_mut_ptr());
        let mut sums = [[_mm256_setzero_ps(); 2]; M];
        if !tile.first {
            for (r, s) in sums.iter_mut().enumerate() {
                // SAFETY (all in this function): in bounds, as the caller asserts.
                unsafe { *s = [_mm256_loadu_ps(c.add(r * ldc)), _mm256_loadu_ps(c.add(r * ldc + 8))] };
            }
        }
        let mut fetch = Fetch::new(tile.fetch, k);
        for i in 0..k {
            fetch.step();
            let (b0, b1) = unsafe { (_mm256_loadu_ps(b.add(i * 16)), _mm256_loadu_ps(b.add(i * 16 + 8))) };
            for (r, s) in sums.iter_mut().enumerate() {
                let a = _mm256_set1_ps(unsafe { *a.add(i * MR + r) });
                s[0] = _mm256_fmadd_ps(a, b0, s[0]);
                s[1] = _mm256_fmadd_ps(a, b1, s[1]);
            }
        }
        let bias = unsafe { [_mm256_loadu_ps(tile.bias.as_ptr()), _mm256_loadu_ps(tile.bias.as_ptr().add(8))] };
        let zero = _mm256_setzero_ps();
        for (r, s) in sums.iter().enumerate() {
            for h in 0..2 {
                if !tile.last {
                    unsafe { _mm256_storeu_ps(c.add(r * ldc + h * 8), s[h]) };
                    continue;
                }
                let mut v = _mm256_add_ps(s[h], bias[h]);
                if tile.relu {
                    // Zero where v < 0 only, so that NaN stays NaN.
                    v = _mm256_blendv_ps(v, zero, _mm256_cmp_ps::<_CMP_LT_OQ>(v, zero));
                }
                unsafe { _mm256_storeu_ps(c.add(r * ldc + h * 8), v) };
            }
        }
    }

    /// The same sums in plain code (unfused), for any CPU.
    pub(super) fn portable(k: usize, group: &[f32], panel: &[f32], c: &mut [f32], ldc: usize, tile: Tile) {
        const MR: usize = 4;
        const NR: usize = 16;
        let mut sums = [[0.0f32; NR]; MR];
        let sums = &mut sums[..tile.rows];
        if !tile.first {
            for (r, s) in sums.iter_mut().enumerate() {
                s.copy_from_slice(&c[r * ldc..r * ldc + NR]);
            }
        }
        for (a, b) in group.chunks_exact(MR).zip(panel.chunks_exact(NR)).take(k) {
            for (s, a) in sums.iter_mut().zip(a) {
                for (s, b) in s.iter_mut().zip(b) {
                    *s += a * b;
                }
            }
        }
        for (r, s) in sums.iter().enumerate() {
            for ((c, s), b) in c[r * ldc..r * ldc + NR].iter_mut().zip(s).zip(tile.bias) {
                *c = match (tile.last, tile.relu) {
                    (false, _) => *s,
                    (true, false) => s + b,
                    (true, true) => super::relu(s + b),
                };
            }
        }
    }
}

impl BatchedEngine {
    /// Starts [`BatchedEngine::workers`] where this process has none yet.
    fn start_workers(&mut self) -> Result<()> {
        let process = std::process::id();
        match self.workers.take() {
            Some((of, pool)) if of == process => self.workers = Some((of, pool)),
            // A forked child's copy of the pool: its threads are the parent's, and its locks may
            // have been held by them at the fork, so it is neither used nor dropped.
            stale => {
                std::mem::forget(stale);
                let n = self.scratch.len() - 1;
                let pool = rayon_core::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .thread_name(|i| format!("ctdg-dense-{i}"))
                    .build()
                    .map_err(|e| failed(format!("cannot start {n} worker thread(s): {e}")))?;
                self.workers = Some((process, pool));
            }
        }
        Ok(())
    }

    /// Computes rows `[at, at + rows)` of every needed value into `scratch`, whose buffers hold
    /// [`BLOCK_ROWS`] rows.
    fn block(&self, scratch: &mut Scratch, inputs: &[&[f32]], at: usize, rows: usize) {
        let n_in = self.inputs.len();
        let Scratch { values, packed } = scratch;
        for (i, op) in self.ops.iter().enumerate() {
            if !self.needed[i] {
                continue;
            }
            let (done, rest) = values.split_at_mut(i);
            // Whole groups of the product's rows: the rows past `rows` are its scratch.
            let out = &mut rest[0][..rows.next_multiple_of(self.kernel.tile().0) * self.widths[n_in + i]];
            let get = |id: usize| -> &[f32] {
                let w = self.widths[id];
                if id < n_in {
                    &inputs[id][at * w..(at + rows) * w]
                } else {
                    &done[id - n_in][..rows * w]
                }
            };
            match op {
                Op::Affine { x, scale, shift } => {
                    for (o, x) in out.chunks_exact_mut(scale.len()).zip(get(*x).chunks_exact(scale.len())) {
                        for (((o, x), a), b) in o.iter_mut().zip(x).zip(scale).zip(shift) {
                            *o = x * a + b;
                        }
                    }
                }
                Op::Binary { a, b, op } => {
                    let f = match op {
                        Binary::Add => |a: f32, b: f32| a + b,
                        Binary::Sub => |a, b| a - b,
                        Binary::Mul => |a, b| a * b,
                        Binary::Div => |a, b| a / b,
                        // As ONNX's Min and Max: NaN in, NaN out.
                        Binary::Min => |a: f32, b: f32| if a.is_nan() || b.is_nan() { f32::NAN } else { a.min(b) },
                        Binary::Max => |a: f32, b: f32| if a.is_nan() || b.is_nan() { f32::NAN } else { a.max(b) },
                    };
                    for ((o, a), b) in out.iter_mut().zip(get(*a)).zip(get(*b)) {
                        *o = f(*a, *b);
                    }
                }
                Op::Unary { x, op } => {
                    for (o, x) in out.iter_mut().zip(get(*x)) {
                        *o = match op {
                            Unary::Relu => relu(*x),
                            Unary::Tanh => x.tanh(),
                            Unary::Sigmoid => sigmoid(*x),
                        };
                    }
                }
                Op::Gather { x, columns } => {
                    let source = get(*x);
                    let w = self.widths[*x];
                    for (o, row) in out.chunks_exact_mut(columns.len()).zip(source.chunks_exact(w)) {
                        for (o, c) in o.iter_mut().zip(columns) {
                            *o = row[*c];
                        }
                    }
                }
                Op::Concat { parts } => {
                    let width = self.widths[n_in + i];
                    let mut from = 0;
                    for p in parts {
                        let w = self.widths[*p];
                        for (o, row) in out.chunks_exact_mut(width).zip(get(*p).chunks_exact(w)) {
                            o[from..from + w].copy_from_slice(row);
                        }
                        from += w;
                    }
                }
                Op::Dense { parts, weight, bias, relu } => {
                    let parts: Vec<(&[f32], usize)> = parts.iter().map(|p| (get(*p), self.widths[*p])).collect();
                    product(self.kernel, &parts, rows, weight, bias, *relu, out, packed);
                }
            }
        }
    }
}

impl Engine for BatchedEngine {
    fn name(&self) -> &'static str {
        "dense"
    }

    fn run(&mut self, inputs: &[Input<'_>], outputs: &mut [Output]) -> Result<()> {
        // Inputs in value order, checked against the widths the graph declares.
        let mut rows = None;
        let data = self
            .inputs
            .iter()
            .map(|(name, width)| {
                let input = inputs.iter().find(|i| i.name == name).ok_or_else(|| failed(format!("no value given for graph input `{name}`")))?;
                let r = input.shape.first().copied().unwrap_or(0);
                if input.shape.iter().product::<usize>() != input.data.len() || r * width != input.data.len() {
                    return Err(failed(format!("input `{name}` of shape {:?}: a row has {width} floats", input.shape)));
                }
                if rows.is_some_and(|rows| rows != r) {
                    return Err(failed(format!("input `{name}` has {r} rows, another input {}", rows.unwrap_or(0))));
                }
                rows = Some(r);
                Ok(input.data)
            })
            .collect::<Result<Vec<&[f32]>>>()?;
        let rows = rows.unwrap_or(0);
        let wanted = outputs
            .iter()
            .map(|o| {
                self.outputs.iter().position(|(name, _)| *name == o.name).ok_or_else(|| failed(format!("the graph has no output `{}`", o.name)))
            })
            .collect::<Result<Vec<usize>>>()?;
        for (output, &at) in outputs.iter_mut().zip(&wanted) {
            let value = &self.outputs[at].1;
            output.shape.clear();
            output.shape.push(rows);
            output.shape.extend_from_slice(&value.dims);
            // Every value is written by a block below: resized, not cleared.
            output.data.resize(rows * value.width(), 0.0);
        }
        // Blocks of rows, claimed one at a time by whichever worker is free, so that a core the
        // host slows down (a VM's often is) does fewer blocks instead of holding up the batch:
        // at most BLOCK_ROWS, whole tiles, and as many as a multiple of the threads, of nearly
        // equal size, so that no worker is left with one block more of full size than another.
        let threads = self.scratch.len().min(rows * self.macs_per_row / MIN_MACS_PER_THREAD).max(1);
        let mr = self.kernel.tile().0;
        let even = rows.div_ceil(BLOCK_ROWS).next_multiple_of(threads).max(threads);
        let block = rows.div_ceil(even).next_multiple_of(mr).max(mr);
        let blocks = rows.div_ceil(block);
        let n_in = self.inputs.len();
        for scratch in &mut self.scratch[..threads] {
            scratch.values.resize_with(self.ops.len(), Vec::new);
            for (buffer, width) in scratch.values.iter_mut().zip(&self.widths[n_in..]) {
                buffer.resize(BLOCK_ROWS * width, 0.0);
            }
        }
        // Each block's slice of each output.
        let mut slices: Vec<Vec<&mut [f32]>> = (0..blocks).map(|_| Vec::with_capacity(wanted.len())).collect();
        for (output, &at) in outputs.iter_mut().zip(&wanted) {
            let width = self.outputs[at].1.width();
            let mut rest = output.data.as_mut_slice();
            for slice in slices.iter_mut() {
                let (mine, others) = rest.split_at_mut((block * width).min(rest.len()));
                slice.push(mine);
                rest = others;
            }
        }
        let queue = std::sync::Mutex::new(slices.into_iter().enumerate());
        if threads > 1 {
            self.start_workers()?;
        }
        // The buffers are taken out for the run, so that the workers can share `self`.
        let mut scratch = std::mem::take(&mut self.scratch);
        let workers = self.workers.as_ref().filter(|_| threads > 1).map(|(_, pool)| pool);
        let (this, data, wanted, queue) = (&*self, &data, &wanted, &queue);
        let work = |scratch: &mut Scratch| loop {
            let Some((b, mut mine)) = queue.lock().expect("no worker panics holding the queue").next() else { break };
            let (at, n) = (b * block, block.min(rows - b * block));
            this.block(scratch, data, at, n);
            for (slice, &o) in mine.iter_mut().zip(wanted) {
                let value = &this.outputs[o].1;
                let w = value.width();
                let source: &[f32] = if value.id < n_in { &data[value.id][at * w..(at + n) * w] } else { &scratch.values[value.id - n_in][..n * w] };
                slice.copy_from_slice(source);
            }
        };
        // The calling thread is one of the workers.
        let (first, others) = scratch.split_first_mut().expect("an engine has a scratch per thread");
        match workers {
            Some(workers) => workers.in_place_scope(|s| {
                for scratch in others.iter_mut().take(threads - 1) {
                    s.spawn(move |_| work(scratch));
                }
                work(first);
            }),
            _ => work(first),
        }
        self.scratch = scratch;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message as _;
    use crate::backend::dense::tests::{ints, model, node, tensor, value, values};
    #[cfg(feature = "tract")]
    use crate::backend::{tract::TractEngine, BackendOptions};

    fn repo(path: &str) -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
    }

    /// Every shipped counterfactual model lowers, and on every kernel this CPU runs agrees with
    /// tract on the same inputs, over a batch that is not a whole number of tiles or blocks.
    #[cfg(feature = "tract")]
    #[test]
    fn every_shipped_counterfactual_model_matches_tract_on_every_kernel() {
        for env in ["acrobot", "halfcheetah", "ant", "diabetes"] {
            for framework in ["s-ctdg", "wre-ctdg"] {
                let info = ModelInfo::read(&repo(&format!("models/{env}/{framework}.onnx"))).unwrap();
                let rows = 517;
                let shapes: Vec<Vec<usize>> = info
                    .inputs
                    .iter()
                    .map(|t| std::iter::once(rows).chain(row_dims(&t.name, t.shape.as_ref().unwrap()).unwrap()).collect())
                    .collect();
                let data: Vec<Vec<f32>> = shapes
                    .iter()
                    .enumerate()
                    .map(|(k, s)| (0..s.iter().product::<usize>()).map(|i| ((i * 7919 + k * 31) % 2000) as f32 / 1000.0 - 1.0).collect())
                    .collect();
                let inputs: Vec<Input> = info.inputs.iter().zip(&shapes).zip(&data).map(|((t, s), d)| Input { name: &t.name, shape: s, data: d }).collect();
                let names: Vec<&str> = info.outputs.iter().filter(|t| t.dtype == "float").map(|t| t.name.as_str()).collect();
                let mut want: Vec<Output> = names.iter().map(|n| Output::named(n)).collect();
                TractEngine::load(&info, 1, &BackendOptions::default()).unwrap().run(&inputs, &mut want).unwrap();
                for kernel in Kernel::available() {
                    for threads in [1, 2] {
                        let mut engine = BatchedEngine::lower_with(&info, &[], threads, kernel).unwrap_or_else(|why| panic!("{env} {framework}: {why}"));
                        let mut got: Vec<Output> = names.iter().map(|n| Output::named(n)).collect();
                        engine.run(&inputs, &mut got).unwrap();
                        for (g, w) in got.iter().zip(&want) {
                            assert_eq!(g.shape, w.shape, "{env} {framework} {}", g.name);
                            let worst = g.data.iter().zip(&w.data).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0.0f32, f32::max);
                            assert!(worst <= 2e-5, "{env} {framework} {} on {kernel:?} x{threads}: relative error {worst}", g.name);
                        }
                    }
                }
            }
        }
    }

    /// A kernel this CPU does not run is refused, not run (on a CPU that runs every kernel there
    /// is none to refuse).
    #[test]
    fn a_kernel_the_cpu_lacks_is_refused() {
        let info = ModelInfo::read(&repo("models/acrobot/s-ctdg.onnx")).unwrap();
        for kernel in [Kernel::Portable, Kernel::Avx2Fma, Kernel::Avx512] {
            let lowered = BatchedEngine::lower_with(&info, &[], 1, kernel);
            match Kernel::available().contains(&kernel) {
                true => assert!(lowered.is_ok(), "{kernel:?}"),
                false => assert!(lowered.is_err_and(|why| why.contains("does not run")), "{kernel:?}"),
            }
        }
    }

    /// Every kernel's pack lays a group out as the one-value-at-a-time loop does, whatever the
    /// width (whole vectors, a remainder, less than one) and however many rows the group has.
    #[test]
    fn every_kernel_packs_a_group_as_the_plain_loop_does() {
        for kernel in Kernel::available() {
            let mr = kernel.tile().0;
            for width in [1, 3, 12, 15, 16, 17, 33, 517] {
                for rows in [1, mr / 2 + 1, mr - 1, mr] {
                    let rows_of: Vec<f32> = (0..rows * width).map(|i| i as f32 + 0.5).collect();
                    let (mut packed, mut expected) = (vec![f32::NAN; width * mr], vec![f32::NAN; width * mr]);
                    pack(kernel, &rows_of, width, &mut packed);
                    pack_columns(&rows_of, width, 0, mr, &mut expected);
                    assert_eq!(packed, expected, "{kernel:?}: {rows} rows of {width}");
                }
            }
        }
    }

    /// The next slice's lines are shared among the groups so that each is fetched once.
    #[test]
    fn the_groups_fetch_the_next_slice_once_in_whole_lines() {
        let next: Vec<f32> = (0..256 * 32).map(|i| i as f32).collect();
        for (len, groups) in [(256 * 32, 8), (256 * 32, 1), (24 * 16, 16), (16, 3), (0, 4), (7 * 16, 2)] {
            let parts: Vec<&[f32]> = (0..groups).map(|g| share(&next[..len], groups, g)).collect();
            assert_eq!(parts.concat(), &next[..len], "{len} floats over {groups} groups");
            let starts = parts.iter().filter(|p| !p.is_empty()).map(|p| (p.as_ptr() as usize - next.as_ptr() as usize) / 4);
            assert!(parts.iter().all(|p| p.len() % LINE == 0) && starts.into_iter().all(|at| at % LINE == 0), "{len} over {groups}");
        }
    }

    /// An engine reused on batches of other sizes and values (its buffers resized, never
    /// cleared) gives what a new engine gives each batch, on every kernel.
    #[test]
    fn a_reused_engine_keeps_nothing_of_earlier_batches() {
        let info = ModelInfo::read(&repo("models/acrobot/s-ctdg.onnx")).unwrap();
        let batch = |rows: usize, seed: usize| -> (Vec<Vec<usize>>, Vec<Vec<f32>>) {
            let widths = [12, 6, 3, 3]; // state [2, 6], next_state, action, cf_action
            let shapes: Vec<Vec<usize>> = widths.iter().map(|w| vec![rows, *w]).collect();
            let data = widths.iter().enumerate().map(|(k, w)| (0..rows * w).map(|i| ((i * 7919 + k * 31 + seed) % 2000) as f32 / 1000.0 - 1.0).collect()).collect();
            (shapes, data)
        };
        let run = |engine: &mut BatchedEngine, (shapes, data): &(Vec<Vec<usize>>, Vec<Vec<f32>>)| -> Vec<Output> {
            let names = ["state", "next_state", "action", "cf_action"];
            let shapes: Vec<Vec<usize>> = shapes.iter().zip(names).map(|(s, n)| if n == "state" { vec![s[0], 2, 6] } else { s.clone() }).collect();
            let inputs: Vec<Input> = names.iter().zip(&shapes).zip(data).map(|((name, shape), data)| Input { name, shape, data }).collect();
            let mut out = vec![Output::named("cf_next_state"), Output::named("cf_reward")];
            engine.run(&inputs, &mut out).unwrap();
            out
        };
        for kernel in Kernel::available() {
            let mut reused = BatchedEngine::lower_with(&info, &[], 2, kernel).unwrap();
            for (rows, seed) in [(517, 1), (13, 2), (0, 3), (250, 4), (517, 5)] {
                let b = batch(rows, seed);
                let fresh = run(&mut BatchedEngine::lower_with(&info, &[], 2, kernel).unwrap(), &b);
                let again = run(&mut reused, &b);
                for (a, f) in again.iter().zip(&fresh) {
                    assert_eq!((&a.shape, &a.data), (&f.shape, &f.data), "{kernel:?}, {rows} rows: {}", a.name);
                }
            }
        }
    }

    /// A row's outputs are the same, bit for bit, alone and in a batch, wherever in its group
    /// of the microkernel's rows it falls: the kernels compute a group's live rows only, and
    /// each row as in a whole group.
    #[test]
    fn a_row_gives_the_same_outputs_alone_and_in_any_batch() {
        let info = ModelInfo::read(&repo("models/acrobot/s-ctdg.onnx")).unwrap();
        let names = ["state", "next_state", "action", "cf_action"];
        let widths = [12, 6, 3, 3]; // state [2, 6], next_state, action, cf_action
        let rows = 29; // two whole groups of the AVX-512 tile and five rows, or four of AVX2's
        let data: Vec<Vec<f32>> = widths.iter().enumerate().map(|(k, w)| (0..rows * w).map(|i| ((i * 7919 + k * 31) % 2000) as f32 / 1000.0 - 1.0).collect()).collect();
        let run = |engine: &mut BatchedEngine, from: usize, to: usize| -> Vec<Vec<f32>> {
            let shapes: Vec<Vec<usize>> = names.iter().zip(widths).map(|(n, w)| if *n == "state" { vec![to - from, 2, 6] } else { vec![to - from, w] }).collect();
            let inputs: Vec<Input> = names.iter().zip(&shapes).zip(widths.iter().zip(&data)).map(|((name, shape), (w, d))| Input { name, shape, data: &d[from * w..to * w] }).collect();
            let mut out = vec![Output::named("cf_next_state"), Output::named("cf_reward")];
            engine.run(&inputs, &mut out).unwrap();
            out.into_iter().map(|o| o.data).collect()
        };
        for kernel in Kernel::available() {
            for threads in [1, 2] {
                let mut engine = BatchedEngine::lower_with(&info, &[], threads, kernel).unwrap();
                let whole = run(&mut engine, 0, rows);
                for (from, to) in [(0, 1), (28, 29), (5, 6), (3, 17), (11, 29), (0, 13)] {
                    let part = run(&mut engine, from, to);
                    for ((p, w), width) in part.iter().zip(&whole).zip([6, 1]) {
                        assert!(p.iter().zip(&w[from * width..to * width]).all(|(a, b)| a.to_bits() == b.to_bits()), "{kernel:?} x{threads}: rows {from}..{to}");
                    }
                }
            }
        }
    }

    /// The S-CTDG's two heads (the next state's 6 columns and the reward's 1) read the same
    /// trunk and become one product of one panel; the trunk's products stay as they were.
    #[test]
    fn heads_over_the_same_trunk_are_one_product() {
        let info = ModelInfo::read(&repo("models/acrobot/s-ctdg.onnx")).unwrap();
        for kernel in Kernel::available() {
            let engine = BatchedEngine::lower_with(&info, &[], 1, kernel).unwrap();
            let products: Vec<usize> = engine
                .ops
                .iter()
                .filter_map(|op| match op {
                    Op::Dense { weight, .. } => Some(weight.n),
                    _ => None,
                })
                .collect();
            assert_eq!(products, [512, 512, 512, 256, 7], "{kernel:?}");
        }
    }

    #[test]
    fn graphs_it_cannot_state_are_refused_with_the_reason() {
        let info = ModelInfo::read(&repo("models/acrobot/cql.onnx")).unwrap();
        // The D3QN's int64 argmax is outside this engine; its Q-values are not.
        let why = BatchedEngine::lower(&info, &["action".into()], 1).err().expect("refused");
        assert!(why.contains("ArgMax is not an op this engine has"), "{why}");
        assert!(BatchedEngine::lower(&info, &["q_values".into()], 1).is_ok());
    }

    /// A ReLU read through a relabelling of a product (`Flatten`) is not fused into the product
    /// when the product's value is read under its own name too (by an `Add`, and as an output):
    /// those readers get the product, not its ReLU.
    #[test]
    fn a_relu_of_a_relabelled_product_leaves_its_other_readers_the_product() {
        let dir = tempfile::tempdir().unwrap();
        let nodes = vec![
            node("Gemm", &["x", "w", "b"], "h", &[]),
            node("Flatten", &["h"], "h2", &[]),
            node("Relu", &["h2"], "y", &[]),
            node("Add", &["h", "half"], "z", &[]),
        ];
        let (w, b) = (values(3 * 4, 1), values(4, 2));
        let initializer = vec![tensor("w", &[3, 4], &w), tensor("b", &[4], &b), tensor("half", &[], &[0.5])];
        let outputs = vec![value("y", &[4]), value("z", &[4]), value("h", &[4])];
        let info = model(&dir, nodes, initializer, vec![value("x", &[3])], outputs);
        let rows = 5;
        let x = values(rows * 3, 3);
        let h: Vec<f32> = (0..rows * 4).map(|at| b[at % 4] + (0..3).map(|i| x[at / 4 * 3 + i] * w[i * 4 + at % 4]).sum::<f32>()).collect();
        assert!(h.iter().any(|v| *v < 0.0), "the test needs negative sums for the ReLU to change");
        for kernel in Kernel::available() {
            let mut engine = BatchedEngine::lower_with(&info, &[], 1, kernel).unwrap();
            let mut got = [Output::named("y"), Output::named("z"), Output::named("h")];
            engine.run(&[Input { name: "x", shape: &[rows, 3], data: &x }], &mut got).unwrap();
            let want = [h.iter().map(|v| relu(*v)).collect::<Vec<_>>(), h.iter().map(|v| v + 0.5).collect(), h.clone()];
            for (g, w) in got.iter().zip(&want) {
                assert!(g.data.iter().zip(w).all(|(g, w)| (g - w).abs() <= 1e-5), "{kernel:?} `{}`: {:?} vs {w:?}", g.name, g.data);
            }
        }
    }

    /// The mean width that `auto` decides on counts only the products the outputs need: a
    /// 64-wide product beside the 4-wide one asked for does not widen it.
    #[test]
    fn product_width_counts_only_the_products_the_outputs_need() {
        let dir = tempfile::tempdir().unwrap();
        let nodes = vec![node("Gemm", &["x", "w4"], "y", &[]), node("Gemm", &["x", "w64"], "z", &[])];
        let initializer = vec![tensor("w4", &[3, 4], &values(12, 1)), tensor("w64", &[3, 64], &values(192, 2))];
        let info = model(&dir, nodes, initializer, vec![value("x", &[3])], vec![value("y", &[4]), value("z", &[64])]);
        assert_eq!(BatchedEngine::lower(&info, &["y".into()], 1).unwrap().product_width(), 4.0);
    }

    /// A value of no columns, which the kernels could not chunk into rows, is refused at
    /// lowering, with the reason; and so are a Reshape's dims whose product would wrap round to
    /// the row's width.
    #[test]
    fn values_of_no_columns_are_refused_at_lowering() {
        let dir = tempfile::tempdir().unwrap();
        let refusal = |nodes, initializer, x: &[i64]| {
            let info = model(&dir, nodes, initializer, vec![value("x", x)], vec![value("y", &[1])]);
            BatchedEngine::lower(&info, &[], 1).err().expect("refused")
        };
        let why = refusal(vec![node("Relu", &["x"], "y", &[])], vec![], &[0]);
        assert!(why.contains("input `x` has rows of no values"), "{why}");
        let info = model(&dir, vec![node("Relu", &["x"], "y", &[])], vec![], vec![value("x", &[2, 0])], vec![value("y", &[2, 0])]);
        let why = crate::backend::dense::DenseEngine::lower(&info, "y").err().expect("refused");
        assert!(why.contains("input `x` has rows of no values"), "{why}");
        let slice = vec![ints("s", &[1]), ints("e", &[1]), ints("a", &[1])];
        let why = refusal(vec![node("Slice", &["x", "s", "e", "a"], "y", &[])], slice, &[4]);
        assert!(why.contains("`y` (Slice): a Slice that keeps nothing"), "{why}");
        let why = refusal(vec![node("Gemm", &["x", "w"], "y", &[])], vec![tensor("w", &[3, 0], &[])], &[3]);
        assert!(why.contains("`y` (Gemm): Gemm weight of dims [3, 0]: no outputs"), "{why}");
        // 3 × 6148914691236517206 is 2 once wrapped round in 64 bits.
        let shape = vec![ints("shape", &[-1, 3, 6_148_914_691_236_517_206])];
        let why = refusal(vec![node("Reshape", &["x", "shape"], "y", &[])], shape, &[2]);
        assert!(why.contains("`y` (Reshape): Reshape to [-1, 3, 6148914691236517206]"), "{why}");
    }

    /// Flatten's axis counted from the end (-1 on a row of one axis is axis 1) keeps the batch,
    /// on both dense engines; an axis inside the row is refused.
    #[test]
    fn a_flatten_of_a_negative_axis_is_axis_1() {
        let dir = tempfile::tempdir().unwrap();
        let nodes = |axis: f32| vec![node("Gemm", &["x", "w", "b"], "h", &[]), node("Flatten", &["h"], "y", &[("axis", axis)])];
        let initializer = || vec![tensor("w", &[3, 4], &values(12, 1)), tensor("b", &[4], &values(4, 2))];
        let info = model(&dir, nodes(-1.0), initializer(), vec![value("x", &[3])], vec![value("y", &[4])]);
        assert!(BatchedEngine::lower(&info, &[], 1).is_ok());
        assert!(crate::backend::dense::DenseEngine::lower(&info, "y").is_ok());
        let info = model(&dir, nodes(2.0), initializer(), vec![value("x", &[3])], vec![value("y", &[4])]);
        assert!(BatchedEngine::lower(&info, &[], 1).is_err());
    }

    /// A `Constant` node of a float scalar or list (`value_float`, `value_floats`) is a constant
    /// as a `value` tensor is, and one holding NaN is refused as the model is read.
    #[test]
    fn constants_of_float_attributes_lower_and_nan_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let constant = |name: &str, a: pb::AttributeProto| pb::NodeProto {
            output: vec![name.into()],
            op_type: "Constant".into(),
            attribute: vec![a],
            ..Default::default()
        };
        let float = |f: f32| pb::AttributeProto { name: "value_float".into(), f: Some(f), r#type: Some(1), ..Default::default() };
        let floats = pb::AttributeProto { name: "value_floats".into(), floats: vec![1.0, -1.0, 0.5], r#type: Some(6), ..Default::default() };
        let nodes = |two: f32| {
            vec![
                constant("two", float(two)),
                constant("shift", floats.clone()),
                node("Mul", &["x", "two"], "h", &[]),
                node("Add", &["h", "shift"], "y", &[]),
            ]
        };
        let info = model(&dir, nodes(2.0), vec![], vec![value("x", &[3])], vec![value("y", &[3])]);
        let mut engine = BatchedEngine::lower(&info, &[], 1).unwrap();
        let mut got = [Output::named("y")];
        engine.run(&[Input { name: "x", shape: &[2, 3], data: &[1.0, 2.0, 3.0, 0.0, 0.5, -1.0] }], &mut got).unwrap();
        assert_eq!(got[0].data, [3.0, 3.0, 6.5, 1.0, 0.0, -1.5]);
        let path = dir.path().join("nan.onnx");
        let mut proto = pb::ModelProto::decode(&*std::fs::read(&info.path).unwrap()).unwrap();
        proto.graph.as_mut().unwrap().node = nodes(f32::NAN);
        std::fs::write(&path, proto.encode_to_vec()).unwrap();
        let why = ModelInfo::read(&path).err().unwrap().to_string();
        assert!(why.contains("attribute `value_float` of node `two` (Constant) holds NaN"), "{why}");
    }

    /// A Slice's `steps` (or `axes`) given by the caller is refused, not taken for the default:
    /// a step of 2 would keep every other column.
    #[test]
    fn a_slice_of_computed_steps_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let slice = vec![ints("s", &[0]), ints("e", &[4]), ints("a", &[1])];
        let nodes = vec![node("Slice", &["x", "s", "e", "a", "steps"], "y", &[])];
        let info = model(&dir, nodes, slice, vec![value("x", &[4]), value("steps", &[1])], vec![value("y", &[2])]);
        let why = BatchedEngine::lower(&info, &[], 1).err().expect("refused");
        assert!(why.contains("`y` (Slice): non-constant steps"), "{why}");
    }

    /// An initializer listed among the graph's inputs (an exporter's
    /// `keep_initializers_as_inputs`) is a constant: no input for a caller (or `bench`) to feed.
    #[test]
    fn initializers_listed_among_the_inputs_are_constants() {
        let dir = tempfile::tempdir().unwrap();
        let initializer = vec![tensor("w", &[3, 4], &values(12, 1))];
        let inputs = vec![value("x", &[3]), value("w", &[3, 4])];
        let info = model(&dir, vec![node("Gemm", &["x", "w"], "y", &[])], initializer, inputs, vec![value("y", &[4])]);
        assert_eq!(info.inputs.iter().map(|i| i.name.as_str()).collect::<Vec<_>>(), ["x"]);
        BatchedEngine::lower(&info, &[], 1).unwrap();
    }

    /// A Gemm bias broadcasts to [M, N] (ONNX's unidirectional broadcast): one of dims [N, 1] is
    /// a value per row of the batch, not per output, and both dense engines refuse it, where a
    /// bias of dims [1, N] or [1] is the layer's.
    #[test]
    fn a_gemm_bias_of_one_value_per_batch_row_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let gemm = vec![node("Gemm", &["x", "w", "c"], "y", &[])];
        for (c_dims, ok) in [(&[3i64, 1][..], false), (&[2, 3][..], false), (&[1, 3][..], true), (&[3][..], true), (&[1][..], true)] {
            let count = c_dims.iter().product::<i64>() as usize;
            let initializer = vec![tensor("w", &[4, 3], &values(12, 1)), tensor("c", c_dims, &values(count, 2))];
            let info = model(&dir, gemm.clone(), initializer, vec![value("x", &[4])], vec![value("y", &[3])]);
            let batched = BatchedEngine::lower(&info, &[], 1).map(drop);
            let dense = crate::backend::dense::DenseEngine::lower(&info, "y").map(drop);
            for got in [batched, dense] {
                match got {
                    Ok(()) => assert!(ok, "a bias of dims {c_dims:?} was taken"),
                    Err(why) => assert!(!ok && why.contains(&format!("Gemm bias of dims {c_dims:?} for 3 outputs")), "{c_dims:?}: {why}"),
                }
            }
        }
    }
}
