//! The backend layer: one narrow trait, [`Engine`], between a loaded model and whoever feeds
//! it, with two general implementations: `tract` (pure Rust, CPU; feature `tract`) and `ort`
//! (ONNX Runtime loaded from a shared library at run time, CPU or CUDA; feature `ort`), and two
//! narrow pure-Rust ones for graphs of fully connected layers: [`dense`], one row at a time
//! with no allocation (policies in controllers), and [`batched`], large batches of multi-input
//! graphs (the counterfactual models). It knows nothing of MCAP or of the contract's meaning: named float32 tensors
//! in, named tensors out.
//!
//! [`open`] resolves a [`BackendChoice`] into an engine and says why it chose it.
//!
//! ```no_run
//! use ctdg_infer::backend::{self, BackendChoice, BackendOptions, Input, Output};
//! use ctdg_infer::onnx::ModelInfo;
//!
//! let info = ModelInfo::read("model.onnx".as_ref())?;
//! let mut selection = backend::open(BackendChoice::Auto, &info, &BackendOptions::default())?;
//! eprintln!("{}", selection.reason); // e.g. "ort-cpu: ONNX Runtime 1.32.0 from ... (ort-cuda unavailable: ...; dense passed over: ...)"
//! let x = vec![0.0f32; 4 * 6];
//! let mut outputs = [Output::named("y")];
//! selection.engine.run(&[Input { name: "x", shape: &[4, 6], data: &x }], &mut outputs)?;
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{fmt, path::PathBuf, str::FromStr};

use crate::{error::Result, onnx::ModelInfo};

pub mod batched;
pub mod dense;
#[cfg(feature = "ort")]
pub mod ort;
#[cfg(feature = "tract")]
pub mod tract;

/// The pure-Rust engine that runs any graph when it is built in (tract), else the dense engines:
/// what a policy's batches and `eval` run on unless told otherwise.
pub const PORTABLE: BackendChoice = if cfg!(feature = "tract") { BackendChoice::Tract } else { BackendChoice::Dense };

/// A named, row-major float32 input.
#[derive(Debug, Clone, Copy)]
pub struct Input<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub data: &'a [f32],
}

/// A named output whose buffers are reused from one run to the next.
#[derive(Debug, Clone, Default)]
pub struct Output {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Output {
    pub fn named(name: &str) -> Output {
        Output { name: name.to_string(), ..Output::default() }
    }

    #[cfg(feature = "ort")]
    pub(crate) fn fill(&mut self, shape: impl IntoIterator<Item = usize>, data: &[f32]) {
        self.shape.clear();
        self.shape.extend(shape);
        self.data.clear();
        self.data.extend_from_slice(data);
    }
}

/// A model ready to run.
pub trait Engine: Send {
    /// `tract`, `ort-cpu`, `ort-cuda` or `dense`: the backend actually running the graph.
    fn name(&self) -> &'static str;

    /// Runs the graph on `inputs`, filling each of `outputs` by name.
    fn run(&mut self, inputs: &[Input<'_>], outputs: &mut [Output]) -> Result<()>;
}

/// What the user asked for with `--backend`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackendChoice {
    /// The fastest engine that opens: ONNX Runtime on CUDA; the dense engines where they
    /// outrun ONNX Runtime's CPU provider; that provider; the dense engines; tract (see `auto`
    /// in the source for the rule and the measurements behind it).
    Auto,
    /// ONNX Runtime, on CUDA if it registers, otherwise on its CPU provider.
    Ort,
    /// ONNX Runtime on CUDA, or an error.
    OrtCuda,
    /// ONNX Runtime on its CPU provider.
    OrtCpu,
    /// tract on the CPU.
    Tract,
    /// The pure-Rust [`dense`] and [`batched`] engines on the CPU, for graphs of dense layers, or an
    /// error saying why the graph is not one.
    Dense,
}

impl FromStr for BackendChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Ok(match s {
            "auto" => BackendChoice::Auto,
            "ort" => BackendChoice::Ort,
            "ort-cuda" => BackendChoice::OrtCuda,
            "ort-cpu" => BackendChoice::OrtCpu,
            "tract" => BackendChoice::Tract,
            "dense" => BackendChoice::Dense,
            other => return Err(format!("unknown backend `{other}` (auto, ort, ort-cuda, ort-cpu, tract, dense)")),
        })
    }
}

impl fmt::Display for BackendChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            BackendChoice::Auto => "auto",
            BackendChoice::Ort => "ort",
            BackendChoice::OrtCuda => "ort-cuda",
            BackendChoice::OrtCpu => "ort-cpu",
            BackendChoice::Tract => "tract",
            BackendChoice::Dense => "dense",
        })
    }
}

/// How to build an engine.
#[derive(Debug, Clone, Default)]
pub struct BackendOptions {
    /// ONNX Runtime shared library named outright, the only one tried; otherwise
    /// `ORT_DYLIB_PATH`, else the search: [`BackendOptions::preferred_ort_lib`], the Python
    /// wheel, the system.
    pub ort_lib: Option<PathBuf>,
    /// Who named [`BackendOptions::ort_lib`], as messages cite it (the command line's
    /// `--ort-lib`, the Python module's `ort_lib=`); `None`: "the library given".
    pub ort_lib_origin: Option<&'static str>,
    /// A library the search tries first, and where it came from (the Python module's: the
    /// wheel of its interpreter), its other candidates remaining should that one not load.
    pub preferred_ort_lib: Option<(PathBuf, &'static str)>,
    /// Threads for inference: tract's workers, ONNX Runtime's intra-op pool, the batched dense
    /// engine's threads (the caller's and its workers; the one-row chain runs on the caller's
    /// alone). `None`: one per core for each.
    pub threads: Option<usize>,
    /// Build for this batch size only (every run then has exactly that many rows); `None`
    /// keeps the batch symbolic.
    pub fixed_batch: Option<usize>,
    /// The rows most runs will have (`augment`: its `--batch`, or the rows the job needs where
    /// they are fewer, [`AugmentOptions::rows`](crate::augment::AugmentOptions::rows));
    /// `None`: not known. `auto` reads it: the batched dense engine outruns ONNX Runtime's CPU
    /// provider on large batches only ([`dense_from_rows`]).
    pub rows: Option<usize>,
    /// Other threads of the process need the cores between the engine's runs (`augment`'s
    /// reader and writer): ONNX Runtime's workers then sleep as soon as a run is done instead
    /// of spinning for the next one. Waking them costs a run some microseconds, which a
    /// controller's runs of a few rows would feel and `augment`'s batches do not.
    pub yield_between_runs: bool,
    /// Compute only these graph outputs (empty: all of them). tract then drops the nodes that
    /// feed nothing else from its plan, such as D3QN's argmax when the caller takes the
    /// Q-values; ONNX Runtime computes only the outputs a run asks for in any case.
    pub outputs: Vec<String>,
}

impl BackendOptions {
    /// The threads an engine is given: [`BackendOptions::threads`], or one per core.
    pub fn threads(&self) -> usize {
        self.threads.unwrap_or_else(cores)
    }
}

/// Most threads an engine is given: more than any machine has cores, as each has a state (or
/// a worker) of its own.
pub const MAX_THREADS: usize = 1024;

/// The engine [`open`] built, and one line saying what it is and why.
pub struct Selection {
    pub engine: Box<dyn Engine>,
    pub reason: String,
}

thread_local! {
    /// Depth of [`contain`] calls on this thread: panics inside them are reported as errors,
    /// not printed.
    static CONTAINED: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Runs `f`, turning a panic inside it into an error of `backend`. The engines are
/// third-party code that can panic on a damaged model; a command-line tool must report that as
/// an error about the model, not crash. The panic message is kept for the error instead of
/// being printed (the process's panic hook is wrapped once, and still prints every other panic).
pub(crate) fn contain<T>(backend: &'static str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if CONTAINED.with(|c| c.get()) == 0 {
                previous(info);
            }
        }));
    });
    CONTAINED.with(|c| c.set(c.get() + 1));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    CONTAINED.with(|c| c.set(c.get() - 1));
    result.unwrap_or_else(|payload| {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "an unknown panic".into());
        Err(crate::Error::Backend { backend, why: format!("the engine failed on this model ({message})") })
    })
}

/// Cores available to this process.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// An engine failure as a reason, without the `backend ...:` prefix of its display.
fn reason(e: crate::Error) -> String {
    match e {
        crate::Error::Backend { why, .. } => why,
        other => other.to_string(),
    }
}

/// The pure-Rust dense engines for `model`: one row at a time on [`dense::DenseEngine`] (a
/// chain of layers, no allocation per call) when a plan for one row is asked for, batches on
/// [`batched::BatchedEngine`]; each falls back to the other, and a graph neither can state is
/// refused with both reasons.
fn dense_engine(model: &ModelInfo, options: &BackendOptions) -> Result<Selection> {
    let (first, second): (Lowering, Lowering) =
        if options.fixed_batch == Some(1) { (chain, batched_engine) } else { (batched_engine, chain) };
    first(model, options)
        .or_else(|a| second(model, options).map_err(|b| crate::Error::Backend { backend: "dense", why: format!("{a}; {b}") }))
}

/// A lowering of a graph onto one of the dense engines, or the reason it does not lower.
type Lowering = fn(&ModelInfo, &BackendOptions) -> std::result::Result<Selection, String>;

/// [`dense::DenseEngine`] for `model`, or why the graph is not a chain of dense layers.
fn chain(model: &ModelInfo, options: &BackendOptions) -> std::result::Result<Selection, String> {
    // The chain ends at one output: the one asked for, or the graph's first float output.
    let output = match options.outputs.as_slice() {
        [] => model.outputs.iter().find(|t| t.dtype == "float").map(|t| t.name.as_str()),
        [one] => Some(one.as_str()),
        many => return Err(format!("a chain computes one output, and {} were asked for", many.len())),
    }
    .ok_or("the graph has no float output")?;
    let engine = dense::DenseEngine::lower(model, output).map_err(|why| format!("not a dense chain: {why}"))?;
    let kernels = dense::Kernel::detect().name();
    let reason = format!("dense (CPU, one row at a time, one thread, {kernels} kernels), computing `{output}`");
    Ok(Selection { engine: Box::new(engine), reason })
}

/// [`batched::BatchedEngine`] for `model`, or why the graph is not one of dense layers.
fn batched_engine(model: &ModelInfo, options: &BackendOptions) -> std::result::Result<Selection, String> {
    let (engine, reason) = lower_batched(model, options)?;
    Ok(Selection { engine: Box::new(engine), reason })
}

/// [`batched_engine`]'s engine, as itself, with its reason.
fn lower_batched(model: &ModelInfo, options: &BackendOptions) -> std::result::Result<(batched::BatchedEngine, String), String> {
    let threads = options.threads();
    let engine = batched::BatchedEngine::lower(model, &options.outputs, threads).map_err(|why| format!("not a dense graph: {why}"))?;
    let reason = format!("dense (CPU, batched, {threads} thread(s), {} kernels)", engine.kernel().name());
    Ok((engine, reason))
}

/// A lowering run under [`contain`], as every lowering is: a panic in it on a damaged graph is
/// its refusal too, not a crash.
fn contained<T>(lower: impl FnOnce() -> std::result::Result<T, String>) -> std::result::Result<T, String> {
    contain("dense", || lower().map_err(|why| crate::Error::Backend { backend: "dense", why })).map_err(reason)
}

/// The `auto` rule: the fastest engine that opens for this graph, in the order the
/// measurements of `benches/RESULTS.md` rank them (each section names its machine); the rule
/// tells CPUs apart only by the widest kernels they run ([`dense::Kernel`]):
/// 1. ONNX Runtime on CUDA, when its provider registers;
/// 2. the dense engines, where they keep up with ONNX Runtime's CPU provider or outrun it: one
///    row at a time through a chain of dense layers (a policy in a controller, where the
///    provider's per-call cost dominates), and, on a CPU with AVX2 + FMA or AVX-512, batches of
///    a graph the batched engine lowers whose products are wide ([`WIDE_PRODUCTS`]: the
///    counterfactual models' 256- and 512-wide trunks) and whose runs are large
///    ([`dense_from_rows`]: 2 048 rows with AVX-512, 4 096 with AVX2) or of a size not known;
/// 3. ONNX Runtime's CPU provider, when the library is found;
/// 4. the dense engines, for any graph of dense layers;
/// 5. tract.
///
/// Every step passed over is named in the reason.
fn auto(model: &ModelInfo, options: &BackendOptions) -> Result<Selection> {
    let mut passed = Vec::new();
    #[cfg(feature = "ort")]
    match ort::OrtEngine::load(model, ort::Device::Cuda, options) {
        Ok(engine) => {
            let reason = format!("ort-cuda: {}", engine.library());
            return Ok(Selection { engine: Box::new(engine), reason });
        }
        Err(e) => passed.push(format!("ort-cuda unavailable: {}", reason(e))),
    }
    match dense_first(model, options) {
        Ok(selection) if passed.is_empty() => return Ok(selection),
        Ok(selection) => return Ok(Selection { reason: format!("{} ({})", selection.reason, passed.join("; ")), ..selection }),
        Err(why) => passed.push(why),
    }
    #[cfg(feature = "ort")]
    match ort::OrtEngine::load(model, ort::Device::Cpu, options) {
        Ok(engine) => {
            let reason = format!("ort-cpu: {} ({})", engine.library(), passed.join("; "));
            return Ok(Selection { engine: Box::new(engine), reason });
        }
        Err(e) => passed.push(format!("ort-cpu unavailable: {}", reason(e))),
    }
    #[cfg(not(feature = "ort"))]
    passed.push("this build has no ONNX Runtime support (feature `ort`)".to_string());
    without_onnx_runtime(model, options, passed)
}

/// The mean output width of a graph's matrix products (weighted by their multiply-adds) from
/// which the batched dense engine keeps up with ONNX Runtime's CPU provider at `augment`'s batch
/// of 4096 rows: the counterfactual models' trunks are well above it, the policies' 128-wide
/// layers below it, where neither engine keeps the lead (benches/RESULTS.md).
pub const WIDE_PRODUCTS: f64 = 256.0;

/// The rows a run needs from which the batched dense engine keeps up with ONNX Runtime's CPU
/// provider, by the kernels the CPU runs. Below them the provider led or was level on the
/// shipped counterfactual models: its kernels reach their speed on fewer rows. With AVX2's
/// half-width registers the dense engine needs twice the rows to catch up (benches/RESULTS.md).
pub fn dense_from_rows(kernel: dense::Kernel) -> usize {
    match kernel {
        dense::Kernel::Avx512 => 2048,
        _ => 4096,
    }
}

/// [`auto`]'s second step: the dense engine for `model` where it keeps up with ONNX Runtime's
/// CPU provider or outruns it, or why it does not.
fn dense_first(model: &ModelInfo, options: &BackendOptions) -> std::result::Result<Selection, String> {
    if options.fixed_batch == Some(1) {
        let selection = contained(|| chain(model, options)).map_err(|why| format!("dense passed over: {why}"))?;
        return Ok(Selection { reason: format!("{}: a chain of dense layers, one row at a time", selection.reason), ..selection });
    }
    if dense::Kernel::detect() == dense::Kernel::Portable {
        return Err("dense passed over for batches: this CPU has neither AVX2 + FMA nor AVX-512".into());
    }
    let kernel = dense::Kernel::detect();
    let from = dense_from_rows(kernel);
    match options.rows {
        // `augment --factor 1`: the model is opened to check it, and runs on nothing.
        Some(0) => return Err("dense passed over: the run has no rows for the model".into()),
        Some(rows) if rows < from => {
            return Err(format!(
                "dense passed over: batches of {rows} rows, under the {from} from which it outruns ONNX Runtime with {}",
                kernel.name()
            ))
        }
        _ => {}
    }
    let (engine, reason) = contained(|| lower_batched(model, options)).map_err(|why| format!("dense passed over: {why}"))?;
    let width = engine.product_width();
    if width < WIDE_PRODUCTS {
        return Err(format!(
            "dense passed over: its products average {width:.0} columns, under the {WIDE_PRODUCTS:.0} from which it outruns ONNX Runtime"
        ));
    }
    let reason = format!("{reason}: products {width:.0} columns wide on average, at least {WIDE_PRODUCTS:.0}");
    Ok(Selection { engine: Box::new(engine), reason })
}

/// The pure-Rust end of [`auto`]'s rule, after the steps `passed` over: the dense engines,
/// else tract.
fn without_onnx_runtime(model: &ModelInfo, options: &BackendOptions, mut passed: Vec<String>) -> Result<Selection> {
    match contain("dense", || dense_engine(model, options)) {
        Ok(selection) => {
            let reason = format!("{} ({})", selection.reason, passed.join("; "));
            Ok(Selection { engine: selection.engine, reason })
        }
        Err(e) => {
            passed.push(e.to_string());
            #[cfg(feature = "tract")]
            {
                let engine = tract::TractEngine::load(model, options.threads(), options)?;
                let reason = format!("tract (CPU) [{} thread(s)] ({})", engine.threads(), passed.join("; "));
                Ok(Selection { engine: Box::new(engine), reason })
            }
            #[cfg(not(feature = "tract"))]
            Err(crate::Error::Backend {
                backend: "auto",
                why: format!("no engine of this build runs the graph: {}; {WITHOUT_TRACT}", passed.join("; ")),
            })
        }
    }
}

#[cfg(not(feature = "tract"))]
const WITHOUT_TRACT: &str = "this ctdg-infer was built without the `tract` feature (scripts/demo.sh leaves it out; \
                             `cargo build --release` builds it)";

/// Builds the engine for `choice`. `Auto` never fails for want of ONNX Runtime or a GPU: it
/// takes the fastest engine that opens (`auto`'s rule) and says why in [`Selection::reason`].
pub fn open(choice: BackendChoice, model: &ModelInfo, options: &BackendOptions) -> Result<Selection> {
    if !(1..=MAX_THREADS).contains(&options.threads()) {
        return Err(crate::Error::Usage(format!("{} threads: an engine runs on 1 to {MAX_THREADS}", options.threads())));
    }
    match choice {
        #[cfg(feature = "tract")]
        BackendChoice::Tract => {
            let engine = tract::TractEngine::load(model, options.threads(), options)?;
            let reason = format!("tract (CPU): asked for with --backend tract [{} thread(s)]", engine.threads());
            Ok(Selection { engine: Box::new(engine), reason })
        }
        #[cfg(not(feature = "tract"))]
        BackendChoice::Tract => Err(crate::Error::Backend { backend: "tract", why: WITHOUT_TRACT.into() }),
        BackendChoice::Dense => contain("dense", || dense_engine(model, options)),
        BackendChoice::Auto => auto(model, options),
        #[cfg(feature = "ort")]
        BackendChoice::Ort | BackendChoice::OrtCuda | BackendChoice::OrtCpu => {
            let engine = match choice {
                BackendChoice::OrtCpu => ort::OrtEngine::load(model, ort::Device::Cpu, options)?,
                BackendChoice::OrtCuda => ort::OrtEngine::load(model, ort::Device::Cuda, options)?,
                _ => match ort::OrtEngine::load(model, ort::Device::Cuda, options) {
                    Ok(engine) => engine,
                    Err(cuda) => {
                        let engine = ort::OrtEngine::load(model, ort::Device::Cpu, options)?;
                        let reason = format!("ort-cpu: {} (CUDA unavailable: {})", engine.library(), reason(cuda));
                        return Ok(Selection { engine: Box::new(engine), reason });
                    }
                },
            };
            let reason = format!("{}: {}", engine.name(), engine.library());
            Ok(Selection { engine: Box::new(engine), reason })
        }
        #[cfg(not(feature = "ort"))]
        BackendChoice::Ort | BackendChoice::OrtCuda | BackendChoice::OrtCpu => Err(crate::Error::Backend {
            backend: "ort",
            why: "this ctdg-infer was built without the `ort` feature".into(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(path: &str) -> ModelInfo {
        ModelInfo::read(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(path)).unwrap()
    }

    /// A library caller's thread count is held to the command line's bound before any engine
    /// allocates a state (or a worker) per thread.
    #[test]
    fn thread_counts_past_the_bound_are_refused() {
        let info = model("models/acrobot/s-ctdg.onnx");
        for threads in [0, MAX_THREADS + 1] {
            let options = BackendOptions { threads: Some(threads), ..Default::default() };
            let err = open(BackendChoice::Dense, &info, &options).err().expect("refused").to_string();
            assert!(err.contains(&format!("{threads} threads: an engine runs on 1 to {MAX_THREADS}")), "{err}");
        }
    }

    /// `auto`'s second step on this CPU: a policy one row at a time goes to the dense chain on
    /// every CPU; batches of a counterfactual model's wide products to the batched engine with
    /// AVX2 + FMA or AVX-512, unless they are known to be small; a policy's narrow products and
    /// a convolution graph never.
    #[test]
    fn auto_puts_the_dense_engines_first_where_they_are_faster() {
        let one = BackendOptions { fixed_batch: Some(1), outputs: vec!["q_values".into()], ..Default::default() };
        let policy = dense_first(&model("models/acrobot/cql.onnx"), &one).unwrap();
        assert!(policy.reason.contains("one row at a time") && policy.reason.ends_with("a chain of dense layers, one row at a time"), "{}", policy.reason);
        let batches = BackendOptions::default();
        let vector = dense::Kernel::detect() != dense::Kernel::Portable;
        for env in ["acrobot", "halfcheetah", "ant"] {
            let s_ctdg = dense_first(&model(&format!("models/{env}/s-ctdg.onnx")), &batches);
            match (vector, s_ctdg) {
                (true, Ok(s)) => assert!(s.reason.contains("at least 256") && s.engine.name() == "dense", "{}", s.reason),
                (false, Err(why)) => assert!(why.contains("neither AVX2 + FMA nor AVX-512"), "{why}"),
                (_, other) => panic!("{env}: {:?}", other.map(|s| s.reason)),
            }
        }
        if vector {
            let from = dense_from_rows(dense::Kernel::detect());
            let small = BackendOptions { rows: Some(from - 1), ..Default::default() };
            let why = dense_first(&model("models/acrobot/s-ctdg.onnx"), &small).map(|s| s.reason).unwrap_err();
            assert!(why.contains(&format!("batches of {} rows, under the {from}", from - 1)), "{why}");
            let none = BackendOptions { rows: Some(0), ..Default::default() };
            let why = dense_first(&model("models/acrobot/s-ctdg.onnx"), &none).map(|s| s.reason).unwrap_err();
            assert!(why.ends_with("the run has no rows for the model"), "{why}");
            let large = BackendOptions { rows: Some(from), ..Default::default() };
            assert_eq!(dense_first(&model("models/acrobot/s-ctdg.onnx"), &large).unwrap().engine.name(), "dense");
        }
        let narrow = dense_first(&model("models/acrobot/cql.onnx"), &batches).map(|s| s.reason).unwrap_err();
        assert!(narrow.contains(if vector { "its products average 120 columns, under the 256" } else { "neither AVX2" }), "{narrow}");
        if vector {
            let image = dense_first(&model("models/acrobot/s-ctdg-image.onnx"), &batches).map(|s| s.reason).unwrap_err();
            assert!(image.contains("dense passed over: not a dense graph"), "{image}");
        }
    }

    /// Without ONNX Runtime, `auto` takes the dense engines for a graph of dense layers and
    /// tract for any other, naming what it passed over.
    #[cfg(feature = "tract")]
    #[test]
    fn auto_without_onnx_runtime_takes_dense_then_tract() {
        let options = BackendOptions::default();
        let passed = || vec!["ort-cpu unavailable: none here".to_string()];
        let s_ctdg = without_onnx_runtime(&model("models/acrobot/s-ctdg.onnx"), &options, passed()).unwrap();
        assert_eq!(s_ctdg.engine.name(), "dense");
        assert!(s_ctdg.reason.starts_with("dense (CPU, batched") && s_ctdg.reason.contains("none here"), "{}", s_ctdg.reason);
        // The D3QN's int64 argmax, asked for, is in no dense engine.
        let argmax = BackendOptions { outputs: vec!["action".into()], ..Default::default() };
        let d3qn = without_onnx_runtime(&model("models/acrobot/cql.onnx"), &argmax, passed()).unwrap();
        assert_eq!(d3qn.engine.name(), "tract");
        for why in ["none here", "ArgMax is not an op this engine has", "not a dense chain"] {
            assert!(d3qn.reason.contains(why), "{why}: {}", d3qn.reason);
        }
    }
}
