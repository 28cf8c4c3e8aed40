//! `ctdg_infer`, the Python module: the `ctdg-infer` library on numpy arrays and files, a thin
//! layer as the command line is. [`Counterfactual`] runs a model's abduction and prediction on
//! numpy batches, reading them in place and writing each output once into a new array;
//! [`augment`] and [`evaluate`] (`eval` in Python) run the command line's pipelines with the GIL
//! released; [`Policy`] acts for a controller or a vectorised evaluation.
//!
//! The library's errors become Python exceptions carrying its message: `OSError` (its errno's
//! subclass, such as `FileNotFoundError`) for files, `ValueError` for arguments that cannot work,
//! `ctdg_infer.Error` for the rest. An array of the wrong type or dtype is a `TypeError`, of the
//! wrong shape or layout a `ValueError`, naming the argument, what it needs and what it got; an
//! int outside its bounds a `ValueError`, in the command line's words.
//!
//! Locks: a model or policy sits behind a mutex (its engine runs `&mut`), and no thread holding
//! one ever waits for the GIL. [`Counterfactual`] and [`Policy::act_batch`] take it with the GIL
//! released and let it go before taking the GIL back; [`Policy::act`], one state for a
//! controller, takes it with the GIL held where it is free and runs under both, and where another
//! thread holds it, waits and runs without the GIL, as `act_batch` does.
//!
//! The doc comments of the items Python sees are their docstrings, the same text as the stubs'
//! (`ctdg_infer.pyi`; the tests compare them). The module's documentation, with an example, is
//! `docs/PYTHON.md`.
use std::{
    collections::BTreeMap,
    fmt::Display,
    path::PathBuf,
    sync::{
        mpsc::{self, RecvTimeoutError},
        Mutex, MutexGuard, PoisonError, TryLockError,
    },
    time::Duration,
};

use ctdg_infer::{
    augment::{AugmentOptions, Job, DEFAULT_BATCH, MAX_BATCH, MAX_FRAME_CACHE},
    backend::{self, BackendChoice, BackendOptions, MAX_THREADS},
    contract::{first_non_finite, ActionSpace, Noise},
    dataset::Dataset,
    eval,
    model::CounterfactualModel,
    onnx::ModelInfo,
    policy::{self, Action},
    stop::Stop,
};
use numpy::{
    PyArray1, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::{
    create_exception,
    exceptions::{PyException, PyOSError, PyOverflowError, PyTypeError, PyValueError},
    prelude::*,
    sync::PyOnceLock,
    types::PyType,
};

create_exception!(
    ctdg_infer,
    Error,
    PyException,
    "A failure the ctdg-infer library reports: a model or dataset that breaks the contract, a \
     damaged file, a model and dataset that disagree, a backend that cannot run. The message is \
     the library's."
);

/// The library's error as the Python exception that fits it, carrying its message.
fn raise(e: ctdg_infer::Error) -> PyErr {
    let message = e.to_string();
    match e {
        // OSError(errno, strerror, filename), as Python's own file errors, becomes the errno's
        // subclass (FileNotFoundError, PermissionError...) with its fields set. Rust's text of an
        // errno is libc's strerror, and its " (os error N)" would repeat Python's "[Errno N]".
        ctdg_infer::Error::Io { path, error } => match error.raw_os_error() {
            Some(code) => {
                let text = error.to_string();
                let strerror = text.strip_suffix(&format!(" (os error {code})")).unwrap_or(&text).to_string();
                PyOSError::new_err((code, strerror, path.into_os_string()))
            }
            None => PyOSError::new_err(message),
        },
        // A state a policy cannot be given is a bad argument, as a model's non-finite input is.
        ctdg_infer::Error::Usage(_) | ctdg_infer::Error::NonFiniteState { .. } => PyValueError::new_err(message),
        _ => Error::new_err(message),
    }
}

/// Runs `work` on a thread of its own while this one waits without the GIL, taking it every
/// 50 ms to check for a signal's exception (Ctrl-C: KeyboardInterrupt, which Python raises on
/// its main thread only), which a run holding no GIL could not see: then `stop` is requested,
/// `work` ends at its next batch with nothing written, and the exception is raised (unless the
/// run was past its last batch and finished: then it returns).
fn interruptible<T: Send>(py: Python<'_>, stop: &Stop, work: impl FnOnce() -> ctdg_infer::Result<T> + Send) -> PyResult<T> {
    std::thread::scope(|scope| {
        let (done, mut finished) = mpsc::channel();
        scope.spawn(move || done.send(work()));
        let mut interrupt = None;
        let result = loop {
            // The receiver travels into the wait and back: the wait runs without the GIL.
            let (waited, receiver) = py.detach(move || (finished.recv_timeout(Duration::from_millis(50)), finished));
            finished = receiver;
            match waited {
                Ok(result) => break result,
                Err(RecvTimeoutError::Timeout) => {}
                // The worker panicked; the scope raises its panic when it ends.
                Err(RecvTimeoutError::Disconnected) => return Err(Error::new_err("the run ended without a result")),
            }
            if interrupt.is_none() {
                if let Err(e) = py.check_signals() {
                    // The run ends at its next batch; the exception is raised once it has.
                    stop.request();
                    interrupt = Some(e);
                }
            }
        };
        // A run that finished (its output committed) before it saw the stop returns: a
        // KeyboardInterrupt always means that nothing was written.
        match (result, interrupt) {
            (Ok(done), _) => Ok(done),
            (Err(_), Some(e)) => Err(e),
            (Err(e), None) => Err(raise(e)),
        }
    })
}

/// A report (serde) as the dict the command line's `--json` prints.
fn report<'py>(py: Python<'py>, report: &impl serde::Serialize) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(report).map_err(|e| Error::new_err(format!("the report does not serialise: {e}")))?;
    py.import("json")?.call_method1("loads", (text,))
}

/// A new zeroed float32 array of `shape`, or MemoryError where numpy cannot allocate it (the
/// numpy crate's own constructors panic then).
fn zeros<'py, D: numpy::ndarray::Dimension>(py: Python<'py>, shape: &[usize]) -> PyResult<Bound<'py, numpy::PyArray<f32, D>>> {
    Ok(py.import("numpy")?.call_method1("zeros", (shape.to_vec(), "float32"))?.cast_into::<numpy::PyArray<f32, D>>()?)
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic under the lock was raised as PanicException; the engine's buffers are rewritten
    // by the next run, so the model stays usable.
    mutex.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A policy's action as `Policy.act` returns it.
fn action_object<'py>(py: Python<'py>, action: Action<'_>) -> PyResult<Bound<'py, PyAny>> {
    Ok(match action {
        Action::Discrete(a) => a.into_pyobject(py)?.into_any(),
        Action::Box(values) => PyArray1::from_slice(py, values).into_any(),
    })
}

/// The library of the `onnxruntime` (or `onnxruntime-gpu`) wheel of the running interpreter,
/// which the library's search tries first. The search itself looks in `$VIRTUAL_ENV`, else asks
/// `python3` on `PATH`: neither need be this interpreter (a venv's Python run without
/// activating the venv). `find_spec` locates the package without importing it.
fn running_onnxruntime(py: Python<'_>) -> PyResult<Option<PathBuf>> {
    let spec = py.import("importlib.util")?.call_method1("find_spec", ("onnxruntime",))?;
    if spec.is_none() {
        return Ok(None);
    }
    let locations = spec.getattr("submodule_search_locations")?;
    if locations.is_none() {
        return Ok(None);
    }
    let package: PathBuf = locations.get_item(0)?.extract()?;
    Ok(backend::ort::newest_library(&package.join("capi")))
}

/// The command line's `--backend`, `--ort-lib` and `--threads` (`threads` in its bounds
/// already, [`threads_arg`]).
fn backend_flags(
    py: Python<'_>,
    backend: &str,
    ort_lib: Option<PathBuf>,
    threads: Option<usize>,
) -> PyResult<(BackendChoice, BackendOptions)> {
    let choice = backend.parse::<BackendChoice>().map_err(PyValueError::new_err)?;
    let preferred_ort_lib = match ort_lib {
        Some(_) => None,
        None => running_onnxruntime(py)?.map(|path| (path, "the onnxruntime wheel of this interpreter")),
    };
    Ok((choice, BackendOptions { ort_lib, ort_lib_origin: Some("ort_lib="), preferred_ort_lib, threads, ..BackendOptions::default() }))
}

/// An int argument in `lo..=hi`, else a ValueError naming it in the command line's words for a
/// flag out of its bounds (`factor=-1 is outside 1..=4294967295`), ints of any size and sign
/// alike: extracted straight to `T`, those it cannot hold would raise OverflowError.
fn int_arg<'py, T>(value: &Bound<'py, PyAny>, name: &str, lo: T, hi: T) -> PyResult<T>
where
    T: for<'a> FromPyObject<'a, 'py, Error = PyErr> + PartialOrd + Display,
{
    let outside = || PyValueError::new_err(format!("{name}={value} is outside {lo}..={hi}"));
    match value.extract::<T>() {
        Ok(v) if lo <= v && v <= hi => Ok(v),
        Ok(_) => Err(outside()),
        Err(e) if e.is_instance_of::<PyOverflowError>(value.py()) => Err(outside()),
        Err(e) => Err(e),
    }
}

/// [`int_arg`] for an argument whose None stands for its default.
fn optional_int_arg<'py, T>(value: &Bound<'py, PyAny>, name: &str, lo: T, hi: T) -> PyResult<Option<T>>
where
    T: for<'a> FromPyObject<'a, 'py, Error = PyErr> + PartialOrd + Display,
{
    if value.is_none() {
        return Ok(None);
    }
    int_arg(value, name, lo, hi).map(Some)
}

// The int arguments, each in the bounds of the command line's flag (`#[pyo3(from_py_with)]`
// takes a function's path).
fn factor_arg(v: &Bound<'_, PyAny>) -> PyResult<u32> {
    int_arg(v, "factor", 1, u32::MAX)
}
fn seed_arg(v: &Bound<'_, PyAny>) -> PyResult<u64> {
    int_arg(v, "seed", 0, u64::MAX)
}
fn optional_seed_arg(v: &Bound<'_, PyAny>) -> PyResult<Option<u64>> {
    optional_int_arg(v, "seed", 0, u64::MAX)
}
fn batch_arg(v: &Bound<'_, PyAny>) -> PyResult<usize> {
    int_arg(v, "batch", 1, MAX_BATCH)
}
fn frame_cache_arg(v: &Bound<'_, PyAny>) -> PyResult<Option<usize>> {
    optional_int_arg(v, "frame_cache", 1, MAX_FRAME_CACHE)
}
fn threads_arg(v: &Bound<'_, PyAny>) -> PyResult<Option<usize>> {
    optional_int_arg(v, "threads", 1, MAX_THREADS)
}
fn episodes_arg(v: &Bound<'_, PyAny>) -> PyResult<Option<u64>> {
    optional_int_arg(v, "episodes", 1, eval::MAX_EPISODES)
}
fn parallel_arg(v: &Bound<'_, PyAny>) -> PyResult<Option<usize>> {
    optional_int_arg(v, "parallel", 1, MAX_BATCH)
}

/// The name of an argument's type, as a TypeError names what it got.
fn type_name(value: &Bound<'_, PyAny>) -> String {
    value.get_type().name().map_or_else(|_| "?".to_string(), |n| n.to_string())
}

/// A shape as the messages print it: `[B, 2, 6]` (batched), `[5, 12]`.
fn dims_text(batched: bool, dims: &[usize]) -> String {
    let dims = dims.iter().map(|d| d.to_string());
    let all: Vec<String> = if batched { std::iter::once("B".to_string()).chain(dims).collect() } else { dims.collect() };
    format!("[{}]", all.join(", "))
}

/// The array passed as `name`, checked to be C-contiguous float32 of shape `dims` (after a
/// leading batch of any size when `batched`), borrowed in place.
fn input<'py>(name: &str, array: &Bound<'py, PyAny>, dims: &[usize], batched: bool) -> PyResult<PyReadonlyArrayDyn<'py, f32>> {
    let want = dims_text(batched, dims);
    let untyped = array.cast::<PyUntypedArray>().map_err(|_| {
        PyTypeError::new_err(format!("{name}: expected a numpy float32 array of shape {want}, got {}", type_name(array)))
    })?;
    static MASKED: PyOnceLock<Py<PyType>> = PyOnceLock::new();
    if array.is_instance(MASKED.import(array.py(), "numpy.ma", "MaskedArray")?)? {
        return Err(PyTypeError::new_err(format!(
            "{name}: expected a plain numpy array, got a masked array, whose mask the model would not see \
             (.filled(value) gives one with the masked entries replaced)"
        )));
    }
    let dtype = untyped.dtype();
    if !dtype.is_equiv_to(&numpy::dtype::<f32>(array.py())) {
        return Err(PyTypeError::new_err(format!(
            "{name}: expected float32, got {dtype} (convert with .astype(np.float32))"
        )));
    }
    let shape = untyped.shape();
    let lead = usize::from(batched);
    if shape.len() != dims.len() + lead || shape[lead..] != *dims {
        return Err(PyValueError::new_err(format!("{name}: expected shape {want}, got {}", dims_text(false, shape))));
    }
    // Read in place as f32: numpy can hand over a view at an odd byte offset.
    if !untyped.is_aligned() {
        return Err(PyValueError::new_err(format!(
            "{name}: expected an array aligned for float32, got a view at an unaligned address (np.ascontiguousarray makes a copy)"
        )));
    }
    if !untyped.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name}: expected a C-contiguous array, got strides {:?} (np.ascontiguousarray makes one)",
            untyped.strides()
        )));
    }
    untyped.cast::<PyArrayDyn<f32>>()?.try_readonly().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))
}

/// A counterfactual model (contract §2.1: S-CTDG, WRe-CTDG or a dynamics model) on an engine.
///
/// Opens the ONNX file, checks its declared interface against its contract metadata and builds
/// the engine: `backend` as the command line's `--backend` (auto, ort, ort-cuda, ort-cpu, dense,
/// tract), `threads` its `--threads` (default one per core), `ort_lib` its `--ort-lib` (default:
/// `ORT_DYLIB_PATH`, else the onnxruntime wheel of this interpreter, then where the command line
/// looks).
#[pyclass(module = "ctdg_infer", frozen)]
struct Counterfactual {
    model: Mutex<CounterfactualModel>,
    /// One state after the batch: [N_S, D], or [N_S * C, H, W].
    state: Vec<usize>,
    /// One frame after the batch: [D], or [C, H, W].
    frame: Vec<usize>,
    action_width: usize,
    has_terminated: bool,
    metadata: BTreeMap<String, String>,
    path: PathBuf,
    backend: &'static str,
    reason: String,
}

/// What `Counterfactual.generate` computed for a batch of B rows.
#[pyclass(module = "ctdg_infer", frozen, get_all)]
struct Prediction {
    /// The counterfactual next frame s'_{t+1}: float32 [B, D], or [B, C, H, W] for images.
    cf_next_state: Py<PyArrayDyn<f32>>,
    /// The counterfactual reward r'_{t+1}: float32 [B].
    cf_reward: Py<PyArray1<f32>>,
    /// The probability that the counterfactual step terminates, float32 [B], when the model has
    /// the optional `cf_terminated` output; None otherwise.
    cf_terminated: Option<Py<PyArray1<f32>>>,
}

#[pymethods]
impl Counterfactual {
    #[new]
    #[pyo3(signature = (path, backend = "auto", threads = None, ort_lib = None))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        backend: &str,
        #[pyo3(from_py_with = threads_arg)] threads: Option<usize>,
        ort_lib: Option<PathBuf>,
    ) -> PyResult<Self> {
        let (choice, options) = backend_flags(py, backend, ort_lib, threads)?;
        // As augment's Job::open: its reader and writer, or the caller's Python, need the cores
        // between the engine's runs, which are batches too long to feel the workers' wake-up.
        let options = BackendOptions { yield_between_runs: true, ..options };
        py.detach(|| {
            let info = ModelInfo::read(&path)?;
            let spec = info.spec()?;
            let (has_terminated, metadata) = (info.output("cf_terminated").is_some(), info.metadata.clone());
            let action_width = spec.action_width();
            let (model, reason) = CounterfactualModel::open(info, spec, choice, &options)?;
            let (state, frame) = model.input_dims();
            Ok(Counterfactual {
                backend: model.engine().name(),
                model: Mutex::new(model),
                state,
                frame,
                action_width,
                has_terminated,
                metadata,
                path,
                reason,
            })
        })
        .map_err(raise)
    }

    /// Abduction and prediction for B transitions under counterfactual actions: for each row,
    /// the outcome had `cf_action` been taken in `state` instead of `action`, which led to
    /// `next_state`.
    ///
    /// All four are C-contiguous float32 numpy arrays (not masked ones) with the same B, read in
    /// place (not copied): `state` [B, N_S, D] (images [B, N_S * C, H, W], pixels in [0, 1]),
    /// `next_state` [B, D] (images [B, C, H, W]), `action` and `cf_action` [B, A] (discrete
    /// actions one-hot). The GIL is released while the engine runs; do not write to the inputs
    /// from another thread meanwhile. Returns a `Prediction` whose arrays are new (MemoryError
    /// where numpy cannot allocate them), filled from the engine's output a batch of augment's
    /// size at a time, so that any B runs in one batch's memory. A non-finite input value is
    /// refused (ValueError), and so is a non-finite output (ctdg_infer.Error), naming the row.
    fn generate(
        &self,
        py: Python<'_>,
        state: &Bound<'_, PyAny>,
        next_state: &Bound<'_, PyAny>,
        action: &Bound<'_, PyAny>,
        cf_action: &Bound<'_, PyAny>,
    ) -> PyResult<Prediction> {
        let a = [self.action_width];
        let inputs = [
            input("state", state, &self.state, true)?,
            input("next_state", next_state, &self.frame, true)?,
            input("action", action, &a, true)?,
            input("cf_action", cf_action, &a, true)?,
        ];
        let rows = inputs[0].shape()[0];
        for (name, array) in ["next_state", "action", "cf_action"].into_iter().zip(&inputs[1..]) {
            if array.shape()[0] != rows {
                return Err(PyValueError::new_err(format!(
                    "{name} has {} rows and state {rows}: one row of each per transition",
                    array.shape()[0]
                )));
            }
        }
        let cf_next_state = zeros(py, &[&[rows][..], &self.frame].concat())?;
        let cf_reward = zeros(py, &[rows])?;
        let cf_terminated = self.has_terminated.then(|| zeros(py, &[rows])).transpose()?;
        if rows > 0 {
            let slices = inputs.iter().map(|a| a.as_slice()).collect::<Result<Vec<_>, _>>()?;
            let (mut next_out, mut reward_out) = (cf_next_state.readwrite(), cf_reward.readwrite());
            let mut terminated_out = cf_terminated.as_ref().map(|t| t.readwrite());
            let (next_out, reward_out) = (next_out.as_slice_mut()?, reward_out.as_slice_mut()?);
            let mut terminated_out = terminated_out.as_mut().map(|t| t.as_slice_mut()).transpose()?;
            // In batches of augment's size, so that the engine's buffers stay those of one batch
            // whatever B is.
            let widths: Vec<usize> = inputs.iter().map(|a| a.shape()[1..].iter().product()).collect();
            let frame_len = widths[1];
            py.detach(|| {
                // As augment holds a dataset's transitions: engines differ on NaN, none is given one.
                for (name, (values, &width)) in ["state", "next_state", "action", "cf_action"].into_iter().zip(slices.iter().zip(&widths)) {
                    if let Some((row, value)) = first_non_finite(values, width) {
                        return Err(ctdg_infer::Error::Usage(format!("{name}: row {row} holds the non-finite value {value}")));
                    }
                }
                let mut model = lock(&self.model);
                let part = AugmentOptions { batch: MAX_BATCH, ..AugmentOptions::new(PathBuf::new()) }.rows_per_batch(&model.spec);
                for start in (0..rows).step_by(part) {
                    let n = part.min(rows - start);
                    let of = |i: usize| &slices[i][start * widths[i]..(start + n) * widths[i]];
                    let out = model.predict_rows(n, of(0), of(1), of(2), of(3))?;
                    if let Some(row) = out.first_non_finite_row() {
                        let row = start + row;
                        return Err(ctdg_infer::Error::Data(format!("the model's outputs for row {row} hold a non-finite value")));
                    }
                    next_out[start * frame_len..(start + n) * frame_len].copy_from_slice(out.cf_next_state);
                    reward_out[start..start + n].copy_from_slice(out.cf_reward);
                    if let (Some(to), Some(from)) = (terminated_out.as_deref_mut(), out.cf_terminated) {
                        to[start..start + n].copy_from_slice(from);
                    }
                }
                Ok(())
            })
            .map_err(raise)?;
        }
        Ok(Prediction {
            cf_next_state: cf_next_state.unbind(),
            cf_reward: cf_reward.unbind(),
            cf_terminated: cf_terminated.map(Bound::unbind),
        })
    }

    /// The model's `metadata_props`, all of them (the contract's `ctdg.*` keys among them).
    #[getter]
    fn metadata(&self) -> BTreeMap<String, String> {
        self.metadata.clone()
    }

    /// The shapes `generate` takes after the batch: `state`, `next_state`, `action` and
    /// `cf_action`, as lists.
    #[getter]
    fn input_shapes(&self) -> BTreeMap<&'static str, Vec<usize>> {
        let a = vec![self.action_width];
        BTreeMap::from([("state", self.state.clone()), ("next_state", self.frame.clone()), ("action", a.clone()), ("cf_action", a)])
    }

    /// The engine running the graph: `ort-cuda`, `ort-cpu`, `dense` or `tract`.
    #[getter]
    fn backend(&self) -> &'static str {
        self.backend
    }

    /// Which engine runs the graph and why, naming every engine `auto` passed over (the line the
    /// command line prints as `backend: ...`).
    #[getter]
    fn backend_reason(&self) -> &str {
        &self.reason
    }

    fn __repr__(&self) -> String {
        format!("Counterfactual({:?}, backend={:?})", self.path.display().to_string(), self.backend)
    }
}

// The signature's literals, which Python's `inspect` shows, are the library's defaults.
const _: () = assert!(DEFAULT_BATCH == 4096);

/// Augments the MCAP dataset `src` with `model` into `dst`, as `ctdg-infer augment MODEL SRC -o DST`
/// with the same options (thesis Algorithm 2): `factor - 1` counterfactual transitions per
/// observed one, drawn by `seed`; the output is byte-identical to the command line's for the same
/// arguments. The GIL is released for the whole run, so several threads augment at once (give
/// each `threads=1` to keep them off each other's cores). `dst` appears only when complete;
/// Ctrl-C (KeyboardInterrupt, on the main thread) stops the run at its next batch, and nothing
/// is written.
///
/// `model` is an ONNX file's path, opened for this call on `backend` (with `threads`, `ort_lib`),
/// or a `Counterfactual` opened already, which many calls share (a worker augmenting many files
/// loads its model once); its engine is then the one it was opened on, and `backend`,
/// `threads` and `ort_lib` must be left unset. Calls sharing one take turns on it.
///
/// Returns a dict: `output`, `observed`, `counterfactuals`, `records_copied`, `model_rows`
/// (the rows the model computed: counterfactuals of a transition that drew the same discrete
/// action share one), `seconds`, `backend`, and `backend_reason` (which engine and why).
#[pyfunction]
#[pyo3(signature = (model, src, dst, factor = 4, seed = 0, *, batch = 4096, frame_cache = None,
                    backend = "auto", threads = None, ort_lib = None, progress = false))]
#[allow(clippy::too_many_arguments)]
fn augment<'py>(
    py: Python<'py>,
    model: &Bound<'py, PyAny>,
    src: PathBuf,
    dst: PathBuf,
    #[pyo3(from_py_with = factor_arg)] factor: u32,
    #[pyo3(from_py_with = seed_arg)] seed: u64,
    #[pyo3(from_py_with = batch_arg)] batch: usize,
    #[pyo3(from_py_with = frame_cache_arg)] frame_cache: Option<usize>,
    backend: &str,
    #[pyo3(from_py_with = threads_arg)] threads: Option<usize>,
    ort_lib: Option<PathBuf>,
    progress: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let options = AugmentOptions { output: dst, factor, seed, batch, frame_cache, progress, stop: Stop::default() };
    if let Ok(opened) = model.cast::<Counterfactual>() {
        if backend != "auto" || threads.is_some() || ort_lib.is_some() {
            return Err(PyValueError::new_err(format!(
                "the model is opened already, on {} ({}): backend, threads and ort_lib are for a model given by its path",
                opened.get().backend,
                opened.get().reason
            )));
        }
        let opened = opened.get();
        let done = interruptible(py, &options.stop, || {
            let dataset = Dataset::open(&src)?;
            ctdg_infer::augment::augment(&dataset, &mut lock(&opened.model), &options)
        })?;
        let done = report(py, &done)?;
        done.set_item("backend_reason", &opened.reason)?;
        return Ok(done);
    }
    let model: PathBuf = model.extract().map_err(|e: PyErr| {
        if !e.is_instance_of::<PyTypeError>(py) {
            return e;
        }
        PyTypeError::new_err(format!("model: expected a path or a ctdg_infer.Counterfactual, got {}", type_name(model)))
    })?;
    let (choice, backend_options) = backend_flags(py, backend, ort_lib, threads)?;
    let (done, reason) = interruptible(py, &options.stop, || {
        let mut job = Job::open(&model, &src, choice, &backend_options, &options)?;
        Ok((ctdg_infer::augment::augment(&job.dataset, &mut job.model, &options)?, job.reason))
    })?;
    let done = report(py, &done)?;
    done.set_item("backend_reason", reason)?;
    Ok(done)
}

/// An exported policy (contract §2.2: D3QN or CQL for discrete actions, TD3 or TD3+BC for a box).
///
/// Without `backend`, as in a controller: a single state runs on the dense engine when the graph
/// is a chain of dense layers (no allocation per call), on tract otherwise, and batches on
/// tract (on the dense engine in a build without tract), one thread. With `backend` (as
/// `ctdg-infer eval --backend`), both run on that engine, with `threads` (default one) and
/// `ort_lib` as the command line's flags.
#[pyclass(module = "ctdg_infer", frozen)]
struct Policy {
    inner: Mutex<Acting>,
    /// One state: [N_S, D].
    state: [usize; 2],
    /// Floats of a box action; None for discrete actions.
    box_width: Option<usize>,
    metadata: BTreeMap<String, String>,
    path: PathBuf,
    backend: &'static str,
    reason: String,
}

/// A policy and the buffers its batches reuse.
struct Acting {
    policy: policy::Policy,
    discrete: Vec<u32>,
    boxed: Vec<f32>,
}

#[pymethods]
impl Policy {
    #[new]
    #[pyo3(signature = (path, backend = None, threads = None, ort_lib = None))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        backend: Option<&str>,
        #[pyo3(from_py_with = threads_arg)] threads: Option<usize>,
        ort_lib: Option<PathBuf>,
    ) -> PyResult<Self> {
        let flags = match backend {
            Some(backend) => Some(backend_flags(py, backend, ort_lib, threads.or(Some(1)))?),
            None if threads.is_some() || ort_lib.is_some() => {
                return Err(PyValueError::new_err(
                    "threads and ort_lib choose how a backend runs: name the backend too (tract, dense, ort-cpu, ...)",
                ))
            }
            None => None,
        };
        let policy = py
            .detach(|| match flags {
                Some((choice, options)) => policy::Policy::load_with(&path, choice, &options),
                None => policy::Policy::load(&path),
            })
            .map_err(raise)?;
        let spec = policy.spec();
        let dim = spec.state.numeric_dim().expect("the library loads numeric-state policies only");
        let box_width = match spec.action_space {
            ActionSpace::Discrete(_) => None,
            ActionSpace::Box { dim, .. } => Some(dim),
        };
        let (backend, reason) = policy.engine();
        Ok(Policy {
            state: [spec.stack_len, dim],
            box_width,
            metadata: policy.info.metadata.clone(),
            path,
            backend,
            reason: reason.to_string(),
            inner: Mutex::new(Acting { policy, discrete: Vec::new(), boxed: Vec::new() }),
        })
    }

    /// The action for one state, a C-contiguous float32 array [N_S, D] (the last N_S frames,
    /// oldest first; an episode starts with its first frame repeated): an int for discrete
    /// actions (the argmax of the Q-values), otherwise a float32 array [A] as the graph computes
    /// it, not clipped (within the box for the policies python_train exports, whose tanh is
    /// scaled to it). Another thread's call on this policy is waited for without the GIL (do
    /// not write to `state` from another thread meanwhile).
    fn act<'py>(&self, py: Python<'py>, state: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let state = input("state", state, &self.state, false)?;
        let state = state.as_slice()?;
        let mut acting = match self.inner.try_lock() {
            Ok(acting) => acting,
            Err(TryLockError::Poisoned(poisoned)) => poisoned.into_inner(),
            // Another thread runs the policy (act_batch, without the GIL): waiting for it with
            // the GIL would stall every Python thread. This call then runs without the GIL too,
            // its action copied out so that the lock is let go before the GIL is taken back.
            Err(TryLockError::WouldBlock) => {
                let (discrete, boxed) = py
                    .detach(|| {
                        Ok::<_, ctdg_infer::Error>(match lock(&self.inner).policy.act(state)? {
                            Action::Discrete(a) => (Some(a), Vec::new()),
                            Action::Box(values) => (None, values.to_vec()),
                        })
                    })
                    .map_err(raise)?;
                return action_object(py, discrete.map_or(Action::Box(&boxed), Action::Discrete));
            }
        };
        action_object(py, acting.policy.act(state).map_err(raise)?)
    }

    /// Actions for B states, a C-contiguous float32 array [B, N_S, D]: int64 [B] for discrete
    /// actions, float32 [B, A] for a box (as `act`'s), the states run 65 536 at a time. The GIL
    /// is released while the engine runs (its first batch also builds the batched engine); do
    /// not write to `states` from another thread meanwhile.
    fn act_batch<'py>(&self, py: Python<'py>, states: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let states = input("states", states, &self.state, true)?;
        let rows = states.shape()[0];
        let states = states.as_slice()?;
        let state_len = self.state.iter().product::<usize>();
        let (discrete, boxed) = py
            .detach(|| {
                let mut acting = lock(&self.inner);
                let Acting { policy, discrete, boxed } = &mut *acting;
                // In batches of at most MAX_BATCH states, so that the engine's buffers stay those
                // of one batch whatever B is.
                let (mut all_discrete, mut all_boxed) = (Vec::new(), Vec::new());
                for (k, part) in states.chunks(MAX_BATCH * state_len).enumerate() {
                    // The library counts a batch's states from its start; a state's index is the call's.
                    policy.act_batch(part, discrete, boxed).map_err(|e| match e {
                        ctdg_infer::Error::NonFiniteState { row, value } => ctdg_infer::Error::NonFiniteState { row: k * MAX_BATCH + row, value },
                        ctdg_infer::Error::NonFiniteAction { output, row, value } => {
                            ctdg_infer::Error::NonFiniteAction { output, row: k * MAX_BATCH + row, value }
                        }
                        e => e,
                    })?;
                    all_discrete.extend(discrete.iter().map(|&a| i64::from(a)));
                    all_boxed.extend_from_slice(boxed);
                }
                // Out of the lock before the GIL is taken back.
                Ok::<_, ctdg_infer::Error>((all_discrete, all_boxed))
            })
            .map_err(raise)?;
        Ok(match self.box_width {
            None => PyArray1::from_vec(py, discrete).into_any(),
            Some(width) => PyArray1::from_vec(py, boxed).reshape([rows, width])?.into_any(),
        })
    }

    /// The model's `metadata_props`, all of them (the contract's `ctdg.*` keys among them).
    #[getter]
    fn metadata(&self) -> BTreeMap<String, String> {
        self.metadata.clone()
    }

    /// The shape of one state, (N_S, D).
    #[getter]
    fn state_shape(&self) -> (usize, usize) {
        (self.state[0], self.state[1])
    }

    /// The engine behind `act`: `dense`, `tract`, `ort-cpu`...
    #[getter]
    fn backend(&self) -> &'static str {
        self.backend
    }

    /// Why `act` runs on that engine.
    #[getter]
    fn backend_reason(&self) -> &str {
        &self.reason
    }

    fn __repr__(&self) -> String {
        format!("Policy({:?}, backend={:?})", self.path.display().to_string(), self.backend)
    }
}

/// Evaluates the policy at `policy`, as `ctdg-infer eval` with the same options. Online (no
/// `data`): `episodes` rollouts (default 1000, at most 10 000 000) in the native environment
/// `env` (acrobot or diabetes; default the policy's `ctdg.env`), `parallel` at once (default
/// 256) with the policy batched across them, under observation `noise` (`none` or
/// `observation:normal:MEAN:STD`; default the policy's `ctdg.noise`); episode k depends only on
/// `seed` (default 0) and k. Offline (`data`, an MCAP dataset): agreement with the logged
/// actions, mean Q, action statistics; the rollouts' options are refused beside it
/// (ValueError), as the command line refuses its flags. The GIL is released for the whole run;
/// Ctrl-C (KeyboardInterrupt, on the main thread) stops it at its next batch.
///
/// Returns the dict the command line's `--json` prints.
#[pyfunction]
#[pyo3(name = "eval", signature = (policy, data = None, *, env = None, episodes = None, parallel = None, seed = None,
                                   noise = None, backend = None, threads = None, ort_lib = None))]
#[allow(clippy::too_many_arguments)]
fn evaluate<'py>(
    py: Python<'py>,
    policy: PathBuf,
    data: Option<PathBuf>,
    env: Option<String>,
    #[pyo3(from_py_with = episodes_arg)] episodes: Option<u64>,
    #[pyo3(from_py_with = parallel_arg)] parallel: Option<usize>,
    #[pyo3(from_py_with = optional_seed_arg)] seed: Option<u64>,
    noise: Option<&str>,
    backend: Option<&str>,
    #[pyo3(from_py_with = threads_arg)] threads: Option<usize>,
    ort_lib: Option<PathBuf>,
) -> PyResult<Bound<'py, PyAny>> {
    if let Some(data) = &data {
        let given = [
            ("env", env.is_some()),
            ("episodes", episodes.is_some()),
            ("parallel", parallel.is_some()),
            ("seed", seed.is_some()),
            ("noise", noise.is_some()),
        ];
        let given: Vec<&str> = given.iter().filter(|(_, set)| *set).map(|(name, _)| *name).collect();
        if !given.is_empty() {
            return Err(PyValueError::new_err(format!(
                "{} given with data={}: an offline evaluation replays the dataset's transitions, and the rollouts' \
                 options do not apply to it",
                given.join(", "),
                data.display()
            )));
        }
    }
    // As the command line: tract where built in, else dense; one thread, the batch spanning the
    // environments.
    let backend = backend.map_or_else(|| backend::PORTABLE.to_string(), str::to_string);
    let (choice, options) = backend_flags(py, &backend, ort_lib, threads.or(Some(1)))?;
    let noise = noise.map(str::parse::<Noise>).transpose().map_err(|e| PyValueError::new_err(format!("noise: {e}")))?;
    let online = eval::Online {
        env,
        parallel: parallel.unwrap_or(eval::DEFAULT_PARALLEL),
        episodes: episodes.unwrap_or(eval::DEFAULT_EPISODES),
        seed: seed.unwrap_or(0),
        noise,
        stop: Stop::default(),
    };
    let done = interruptible(py, &online.stop, || {
        let mut policy = policy::Policy::load_with(&policy, choice, &options)?;
        eval::evaluate(&mut policy, data.as_deref(), &online)
    })?;
    report(py, &done)
}

/// ctdg_infer: counterfactual data generation for offline RL, from Python.
///
/// The Rust library of ctdg-infer on numpy arrays and MCAP files: `Counterfactual` (a model's
/// abduction and prediction on batches), `augment` (a dataset multiplied with counterfactual
/// transitions, as `ctdg-infer augment`), `Policy` (actions for states) and `eval` (rollouts in
/// the native environments, as `ctdg-infer eval`). See docs/PYTHON.md.
///
/// Errors: `OSError` (its errno's subclass, with `errno`, `strerror` and `filename`) for files,
/// `ValueError` for arguments that cannot work (ints outside the command line's bounds among
/// them), `ctdg_infer.Error` for everything else the library refuses; arrays of the wrong type or
/// dtype raise `TypeError`, of the wrong shape or layout `ValueError`, naming the expected and
/// given values.
#[pymodule]
#[pyo3(name = "ctdg_infer")]
fn ctdg_infer_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Counterfactual>()?;
    m.add_class::<Prediction>()?;
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(augment, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add("Error", m.py().get_type::<Error>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
