//! The ONNX Runtime engine, through `ort` with the library loaded at run time
//! (`load-dynamic`: nothing is downloaded or linked at build time).
//!
//! The library is looked for in this order: [`BackendOptions::ort_lib`] (`--ort-lib`, `ort_lib=`),
//! `ORT_DYLIB_PATH`, each alone where given; else a preferred library (the Python module's: the
//! wheel of its interpreter), the `onnxruntime` or `onnxruntime-gpu` wheel of the active Python
//! (`$VIRTUAL_ENV`, then `python3` on `PATH`), then the system's `libonnxruntime.so`, the first
//! that loads. One library per process, as a library cannot be unloaded and another loaded in
//! its place: the first that loads and starts is the process's, one that loaded and failed to
//! start stays the answer, and where none loaded another may be named. CUDA is registered with
//! `error_on_failure`, so a session exists on CUDA or not at all: ONNX Runtime's silent
//! fallback to its CPU provider is never taken for CUDA.
//!
//! ```no_run
//! use ctdg_infer::{backend::{ort::{Device, OrtEngine}, BackendOptions, Engine, Input, Output}, onnx::ModelInfo};
//!
//! // A D3QN policy on ONNX Runtime's CPU provider: state [B, N_S, 6] -> q_values [B, 3].
//! let info = ModelInfo::read("models/acrobot/cql.onnx".as_ref())?;
//! let mut engine = OrtEngine::load(&info, Device::Cpu, &BackendOptions::default())?;
//! let state = vec![0.0f32; 2 * 6]; // one state of two frames
//! let mut outputs = [Output::named("q_values")];
//! engine.run(&[Input { name: "state", shape: &[1, 2, 6], data: &state }], &mut outputs)?;
//! println!("{} via {:?}", engine.library(), outputs[0].data); // three Q-values
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{
    borrow::Cow,
    path::{Path, PathBuf},
    process::Command,
    sync::{Mutex, OnceLock, PoisonError},
};

use ort::{
    environment::Environment,
    ep::{self, ExecutionProvider},
    session::{Session, SessionInputValue},
    value::TensorRef,
};

use super::{BackendOptions, Engine, Input, Output};
use crate::{
    error::{Error, Result},
    onnx::ModelInfo,
};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Device {
    Cpu,
    Cuda,
}

/// The process' one ONNX Runtime: where it came from, and its environment.
struct Runtime {
    library: PathBuf,
    version: String,
    environment: Environment,
}

/// Loaded once for the process's life (ONNX Runtime cannot be unloaded).
static RUNTIME: OnceLock<Runtime> = OnceLock::new();
/// The last failed load, which is not tried again (the search can start Python).
static FAILED: Mutex<Option<Failed>> = Mutex::new(None);

struct Failed {
    /// The library named outright; `None`: the search. Another may be named after it.
    asked: Option<PathBuf>,
    /// The search's preferred library: a search preferring another may still find one.
    preferred: Option<PathBuf>,
    why: String,
    /// A library loaded but did not start: it stays loaded, so no other can be.
    for_good: bool,
}

fn failed(why: impl std::fmt::Display) -> Error {
    Error::Backend { backend: "ort", why: why.to_string() }
}

/// The library named outright, by [`BackendOptions::ort_lib`] or else `ORT_DYLIB_PATH`, with
/// which named it.
fn named(options: &BackendOptions) -> Option<(PathBuf, String)> {
    if let Some(path) = &options.ort_lib {
        return Some((path.clone(), options.ort_lib_origin.unwrap_or("the library given").into()));
    }
    std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()).map(|p| (PathBuf::from(p), "ORT_DYLIB_PATH".into()))
}

/// Candidate library paths, most specific first, each with where it came from: the library
/// named outright ([`named`]) alone, where one is; else the preferred one, then the search's,
/// looked for (which can start Python) only once the preferred one has failed.
fn candidates(named: Option<(PathBuf, String)>, options: &BackendOptions) -> impl Iterator<Item = (PathBuf, String)> + '_ {
    let preferred = options.preferred_ort_lib.as_ref();
    let search = named.is_none().then(|| {
        // `onnxruntime` and `onnxruntime-gpu` both install the package folder `onnxruntime`.
        let searched = std::iter::once_with(wheel_libraries)
            .flatten()
            .chain(std::iter::once((PathBuf::from("libonnxruntime.so"), "the system library path".into())))
            // The preferred library is often the active Python's wheel: tried once.
            .filter(move |(path, _)| !preferred.is_some_and(|(first, _)| same_file(path, first)));
        preferred.map(|(path, source)| (path.clone(), source.to_string())).into_iter().chain(searched)
    });
    named.into_iter().chain(search.into_iter().flatten())
}

/// Libraries in the `onnxruntime` wheels of the active Python: the virtual environment's,
/// else the one `python3` on `PATH` reports (asked only then: starting Python costs a
/// fraction of a second; it does not import onnxruntime, which costs more).
fn wheel_libraries() -> Vec<(PathBuf, String)> {
    let found = |packages: &Path| {
        newest_library(&packages.join("onnxruntime/capi"))
            .map(|lib| (lib, format!("the Python package in {}", packages.display())))
    };
    if let Some(venv) = std::env::var_os("VIRTUAL_ENV") {
        let in_venv: Vec<_> = std::fs::read_dir(Path::new(&venv).join("lib"))
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| found(&e.path().join("site-packages")))
            .collect();
        if !in_venv.is_empty() {
            return in_venv;
        }
    }
    let probe = "import importlib.util as u; s = u.find_spec('onnxruntime'); \
                 print(s.submodule_search_locations[0] if s else '')";
    let Ok(out) = Command::new("python3").args(["-c", probe]).output() else { return Vec::new() };
    let text = String::from_utf8_lossy(&out.stdout);
    let package = Path::new(text.trim());
    match package.parent() {
        Some(packages) if !text.trim().is_empty() => found(packages).into_iter().collect(),
        _ => Vec::new(),
    }
}

/// The library in a wheel's `onnxruntime/capi` folder: the wheel ships
/// `libonnxruntime.so.<version>`; take the highest version present, compared as numbers
/// (1.32.0 above 1.9.0). Public for the Python module, which looks in the wheel of the
/// interpreter it runs in.
pub fn newest_library(capi: &Path) -> Option<PathBuf> {
    let version = |p: &PathBuf| -> Vec<u64> {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        name.trim_start_matches("libonnxruntime.so").split('.').filter_map(|n| n.parse().ok()).collect()
    };
    std::fs::read_dir(capi)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("libonnxruntime.so")))
        .max_by_key(version)
}

fn runtime(options: &BackendOptions) -> Result<&'static Runtime> {
    // Held throughout, so that two threads do not both load a library.
    let mut failed_before = FAILED.lock().unwrap_or_else(PoisonError::into_inner);
    let named = named(options);
    if let Some(loaded) = RUNTIME.get() {
        match &named {
            Some((asked, source)) if !same_file(asked, &loaded.library) => {
                return Err(failed(format!(
                    "ONNX Runtime is loaded from {} in this process already; it cannot load {} ({source}) as well",
                    loaded.library.display(),
                    asked.display()
                )))
            }
            _ => return Ok(loaded),
        }
    }
    let asked = named.as_ref().map(|(path, _)| path.clone());
    let preferred = options.preferred_ort_lib.as_ref().map(|(path, _)| path.clone());
    if let Some(before) = failed_before.as_ref().filter(|f| f.for_good || (f.asked == asked && f.preferred == preferred)) {
        return Err(failed(&before.why));
    }
    let mut tried = Vec::new();
    for (path, source) in candidates(named, options) {
        match ort::init_from(&path) {
            Ok(builder) => {
                let version = library_version(&path);
                return match builder.with_name("ctdg-infer").build() {
                    Ok(environment) => Ok(RUNTIME.get_or_init(|| Runtime { library: path, version, environment })),
                    Err(e) => {
                        let why = format!("ONNX Runtime from {} failed to start: {e}", path.display());
                        *failed_before = Some(Failed { asked, preferred, why: why.clone(), for_good: true });
                        Err(failed(why))
                    }
                };
            }
            // A library of an API too old names both versions in its message.
            Err(e) => tried.push(format!("{} ({source}): {e}", path.display())),
        }
    }
    let why = format!("no usable ONNX Runtime library: {}", tried.join("; "));
    *failed_before = Some(Failed { asked, preferred, why: why.clone(), for_good: false });
    Err(failed(why))
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// The release, from the versioned file name the wheels ship (`libonnxruntime.so.1.32.0`).
fn library_version(library: &Path) -> String {
    let name = library.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    name.split_once(".so.").map_or_else(|| "(version not in the file name)".into(), |(_, v)| v.to_string())
}

/// CUDA and cuDNN of the `onnxruntime-gpu` wheel's pip dependencies, if installed beside it.
fn preload_cuda(library: &Path) {
    let Some(site) = library.ancestors().nth(3) else { return };
    let cuda = ["cu13", "cu12"].iter().map(|v| site.join("nvidia").join(v).join("lib")).find(|p| p.is_dir());
    let cudnn = Some(site.join("nvidia/cudnn/lib")).filter(|p| p.is_dir());
    if cuda.is_some() || cudnn.is_some() {
        // A missing piece shows up as a failed CUDA registration, which is reported.
        let _ = ep::cuda::preload_dylibs(cuda.as_deref(), cudnn.as_deref());
    }
}

pub struct OrtEngine {
    session: Session,
    name: &'static str,
    library: String,
}

impl OrtEngine {
    pub fn load(model: &ModelInfo, device: Device, options: &BackendOptions) -> Result<OrtEngine> {
        let runtime = runtime(options)?;
        let library = format!("ONNX Runtime {} from {}", runtime.version, runtime.library.display());
        if device == Device::Cuda {
            if !ep::CUDA::is_available().unwrap_or(false) {
                return Err(failed(format!(
                    "no CUDA execution provider in {library} (a CPU-only build, such as the \
                     `onnxruntime` wheel; `onnxruntime-gpu` has it)"
                )));
            }
            preload_cuda(&runtime.library);
        }
        // Each step fails on its own, so the reason names what is missing.
        let builder = Session::builder(&runtime.environment)
            .and_then(|b| Ok(b.with_intra_threads(options.threads())?))
            .and_then(|b| Ok(b.with_intra_op_spinning(!options.yield_between_runs)?))
            .and_then(|b| match options.fixed_batch {
                Some(n) => Ok(b.with_dimension_override("batch", n as i64)?),
                None => Ok(b),
            })
            .map_err(failed)?;
        let builder = match device {
            Device::Cpu => builder,
            Device::Cuda => {
                let cuda = ep::CUDA::default().with_device_id(0).build().error_on_failure();
                let registered = builder
                    .with_execution_providers([cuda])
                    .map_err(|e| failed(format!("the CUDA execution provider did not register: {e}")))?;
                // Refuse a graph any of whose nodes would run on ONNX Runtime's CPU provider
                // instead: an `ort-cuda` session runs the whole graph on CUDA or does not exist.
                registered.with_disable_cpu_fallback().map_err(failed)?
            }
        };
        let mut builder = builder;
        let session = builder.commit_from_file(&model.path).map_err(|e| match device {
            Device::Cuda => failed(format!(
                "no CUDA session (no usable GPU or driver, or a node the CUDA provider cannot run): {e}"
            )),
            Device::Cpu => Error::Model { path: model.path.clone(), why: format!("ONNX Runtime cannot load it: {e}") },
        })?;
        Ok(OrtEngine {
            session,
            name: if device == Device::Cuda { "ort-cuda" } else { "ort-cpu" },
            library,
        })
    }

    /// Which library runs the graph, and its version.
    pub fn library(&self) -> &str {
        &self.library
    }
}

impl Engine for OrtEngine {
    fn name(&self) -> &'static str {
        self.name
    }

    fn run(&mut self, inputs: &[Input<'_>], outputs: &mut [Output]) -> Result<()> {
        let mut values: Vec<(Cow<'_, str>, SessionInputValue<'_>)> = Vec::with_capacity(inputs.len());
        for input in inputs {
            let tensor = TensorRef::from_array_view((input.shape, input.data)).map_err(failed)?;
            values.push((Cow::Borrowed(input.name), tensor.into()));
        }
        let results = self.session.run(values).map_err(failed)?;
        for output in outputs.iter_mut() {
            let value = results
                .get(output.name.as_str())
                .ok_or_else(|| failed(format!("the graph has no output `{}`", output.name)))?;
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(failed)?;
            output.fill(shape.iter().map(|&d| d as usize), data);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_library_of_a_wheel_is_the_highest_version_as_numbers() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["libonnxruntime.so.1.9.0", "libonnxruntime.so.1.32.0", "libonnxruntime.so.1.4.10", "libonnxruntime_providers_shared.so"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        assert_eq!(newest_library(dir.path()), Some(dir.path().join("libonnxruntime.so.1.32.0")));
    }

    /// A preferred library comes first and the search's candidates after it, the same file
    /// once; a library named outright is the only candidate, cited as its namer named it.
    #[test]
    fn a_preferred_library_is_tried_first_and_the_search_after_it() {
        let preferred = PathBuf::from("/nonexistent/libonnxruntime.so.9.9.9");
        let options = BackendOptions { preferred_ort_lib: Some((preferred.clone(), "the wheel of this interpreter")), ..Default::default() };
        let all: Vec<_> = candidates(None, &options).collect();
        assert_eq!(all[0], (preferred, "the wheel of this interpreter".to_string()));
        assert_eq!(all.last().unwrap(), &(PathBuf::from("libonnxruntime.so"), "the system library path".to_string()));
        assert_eq!(all.len(), candidates(None, &BackendOptions::default()).count() + 1);
        if let Some((wheel, _)) = wheel_libraries().into_iter().next() {
            let options = BackendOptions { preferred_ort_lib: Some((wheel.clone(), "the wheel")), ..Default::default() };
            assert_eq!(candidates(None, &options).filter(|(path, _)| *path == wheel).count(), 1);
        }
        let given = BackendOptions { ort_lib: Some("/x/libonnxruntime.so".into()), ort_lib_origin: Some("ort_lib="), ..options.clone() };
        let alone: Vec<_> = candidates(named(&given), &given).collect();
        assert_eq!(alone, [(PathBuf::from("/x/libonnxruntime.so"), "ort_lib=".to_string())]);
        let unnamed = BackendOptions { ort_lib_origin: None, ..given };
        assert_eq!(named(&unnamed).unwrap().1, "the library given");
    }

    /// A library that fails to load leaves another to be named and loaded. Once one is
    /// loaded, a library named otherwise is refused rather than silently not loaded.
    #[test]
    fn a_failed_load_leaves_another_library_to_load_and_a_loaded_one_is_not_replaced() {
        let bad = BackendOptions { ort_lib: Some("/nonexistent/libonnxruntime.so".into()), ..Default::default() };
        assert!(runtime(&bad).is_err());
        let loaded = match runtime(&BackendOptions::default()) {
            Ok(loaded) => loaded,
            // The test command installs the library and requires it (CTDG_REQUIRE_ORT).
            Err(e) => return assert!(std::env::var_os("CTDG_REQUIRE_ORT").is_none(), "{e}"),
        };
        let same = BackendOptions { ort_lib: Some(loaded.library.clone()), ..Default::default() };
        assert_eq!(runtime(&same).unwrap().library, loaded.library);
        let message = runtime(&bad).err().unwrap().to_string();
        assert!(message.contains("is loaded from") && message.contains("it cannot load /nonexistent/libonnxruntime.so"), "{message}");
    }
}
