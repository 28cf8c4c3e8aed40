//! The `ctdg-infer` command line: a thin layer over the library. Flags are parsed here (clap,
//! each into its typed value) and resolved into built objects (dataset, model, engine,
//! options) in one place, [`run`].
use std::{
    fmt::Display,
    io::{IsTerminal, Write},
    path::{Path, PathBuf},
    process::ExitCode,
    str::FromStr,
};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use ctdg_infer::{
    augment::{augment, AugmentOptions, Job, DEFAULT_BATCH, MAX_BATCH, MAX_FRAME_CACHE},
    backend::{self, BackendChoice, BackendOptions, MAX_THREADS},
    bench,
    contract::Noise,
    dataset, eval,
    inspect::inspect,
    onnx::ModelInfo,
    policy::Policy,
};

/// A parser of numbers within `lo..=hi`, so that a hostile value is refused with the bound
/// before any work starts.
fn within<T>(lo: T, hi: T) -> impl Fn(&str) -> Result<T, String> + Clone
where
    T: FromStr + PartialOrd + Display + Copy + Send + Sync + 'static,
    T::Err: Display,
{
    move |s| {
        let v: T = s.trim().parse().map_err(|e| format!("`{s}` is not a number here: {e}"))?;
        // Written so that NaN, which compares false, is refused too.
        if v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(format!("{s} is outside {lo}..={hi}"))
        }
    }
}

#[derive(Parser)]
#[command(name = "ctdg-infer", version, about = "Counterfactual data generation for offline RL: run CTDG models on MCAP datasets")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct BackendFlags {
    /// auto (the fastest that opens: ort-cuda, then dense where it keeps up with ort-cpu for
    /// this graph, batch and CPU (the rule is in the README), ort-cpu, dense, tract), ort,
    /// ort-cuda, ort-cpu, tract, or dense (pure Rust, for graphs of dense layers, as the
    /// shipped numeric-state models are).
    #[arg(long, default_value = "auto")]
    backend: BackendChoice,
    #[command(flatten)]
    engine: EngineFlags,
}

/// What every command's engines share.
#[derive(clap::Args)]
struct EngineFlags {
    /// ONNX Runtime shared library (otherwise ORT_DYLIB_PATH, the Python wheel, the system).
    #[arg(long, value_name = "PATH")]
    ort_lib: Option<PathBuf>,
    /// Threads of the engine: ONNX Runtime's intra-op pool, tract's and the dense engine's
    /// workers [default: one per core; `eval`: 1, its environments being batched].
    #[arg(long, value_parser = within(1, MAX_THREADS))]
    threads: Option<usize>,
}

impl EngineFlags {
    fn options(self) -> BackendOptions {
        BackendOptions { ort_lib: self.ort_lib, ort_lib_origin: Some("--ort-lib"), threads: self.threads, ..BackendOptions::default() }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Augment a dataset with counterfactual transitions (thesis Algorithm 2).
    Augment {
        model: PathBuf,
        data: PathBuf,
        /// Output file [default: DATA with `.augmented.mcap` in place of its extension].
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// The dataset grows by this factor: FACTOR - 1 counterfactuals per transition.
        #[arg(long, default_value_t = 4, value_parser = within(1, u32::MAX))]
        factor: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Model rows per batch (fewer for image states whose frames would take over 64 MiB).
        #[arg(long, default_value_t = DEFAULT_BATCH, value_parser = within(1, MAX_BATCH))]
        batch: usize,
        /// Image states: decoded frames kept to assemble stacks; a transition may name only
        /// frames among the last FRAMES written before it [default: as many as the dataset's
        /// transitions reach back, a few where each frame is written near them].
        #[arg(long, value_name = "FRAMES", value_parser = within(1usize, MAX_FRAME_CACHE))]
        frame_cache: Option<usize>,
        #[command(flatten)]
        backend: BackendFlags,
    },
    /// Inference throughput per backend and batch size, against this CPU's computed float32
    /// peak and the best matrix product its engines reach.
    Bench {
        model: PathBuf,
        /// Batch sizes, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8,64,512,4096", value_parser = within(1, MAX_BATCH))]
        batch: Vec<usize>,
        /// `all` (every backend that runs the model here; the others are listed as skipped) or a
        /// comma-separated list (auto, ort, ort-cuda, ort-cpu, tract, dense), each of which must run it.
        #[arg(long, default_value = "all")]
        backend: bench::Backends,
        /// Seconds of timed runs per backend and batch size, after a warm-up, in turns taken by the backends in rotation.
        #[arg(long, default_value_t = 5.0, value_parser = within(0.001, 3600.0))]
        seconds: f64,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Also write the report as JSON to PATH (whole or not at all) beside the table or the
        /// printed JSON: one run gives both.
        #[arg(long, value_name = "PATH")]
        export_json: Option<PathBuf>,
        #[command(flatten)]
        engine: EngineFlags,
    },
    /// Evaluate a policy: rollouts in a native environment, or offline on a dataset.
    Eval {
        policy: PathBuf,
        /// Evaluate offline on this dataset's logged transitions instead of by rollouts (the
        /// rollouts' flags, --env to --noise, do not apply).
        data: Option<PathBuf>,
        /// Native environment: acrobot or diabetes [default: the policy's `ctdg.env`].
        #[arg(long, conflicts_with = "data")]
        env: Option<String>,
        #[arg(long, default_value_t = eval::DEFAULT_EPISODES, value_parser = within(1u64, eval::MAX_EPISODES), conflicts_with = "data")]
        episodes: u64,
        /// Environments stepped together, the policy batched across them.
        #[arg(long, default_value_t = eval::DEFAULT_PARALLEL, value_parser = within(1, MAX_BATCH), conflicts_with = "data")]
        parallel: usize,
        #[arg(long, default_value_t = 0, conflicts_with = "data")]
        seed: u64,
        /// Observation noise, `none` or `observation:normal:MEAN:STD` [default: the policy's `ctdg.noise`].
        #[arg(long, value_parser = |s: &str| s.parse::<Noise>(), conflicts_with = "data")]
        noise: Option<Noise>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// tract (the default where built in, else dense), dense, ort-cpu, ort-cuda, ort, auto.
        #[arg(long, default_value_t = backend::PORTABLE)]
        backend: BackendChoice,
        #[command(flatten)]
        engine: EngineFlags,
    },
    /// Show what a model (.onnx) or a dataset (.mcap) declares.
    Inspect {
        file: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
}

fn default_output(data: &Path) -> PathBuf {
    let stem = data.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    data.with_file_name(format!("{stem}.augmented.mcap"))
}

/// A line of diagnostics on standard error. A closed standard error is no reason to stop.
fn note(line: std::fmt::Arguments) {
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// Standard output, whose errors name it: a full disk under `> report` is then not taken for
/// an input's or an output file's.
struct Stdout(std::io::StdoutLock<'static>);

impl Write for Stdout {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.write(buf).map_err(Stdout::named)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush().map_err(Stdout::named)
    }
}

impl Stdout {
    fn named(e: std::io::Error) -> std::io::Error {
        std::io::Error::new(e.kind(), format!("standard output: {e}"))
    }
}

fn run(cli: Cli) -> Result<()> {
    let mut out = Stdout(std::io::stdout().lock());
    match cli.command {
        Command::Augment { model, data, output, factor, seed, batch, frame_cache, backend: flags } => {
            let output = match output {
                Some(output) => output,
                // A directory is refused by name as the dataset is opened.
                None if std::fs::metadata(&data).is_ok_and(|m| !m.is_file() && !m.is_dir()) => {
                    anyhow::bail!("{} is not a regular file (a pipe?): name the output with -o", data.display())
                }
                None => default_output(&data),
            };
            let options =
                AugmentOptions { output, factor, seed, batch, frame_cache, progress: std::io::stderr().is_terminal(), stop: Default::default() };
            let backend_options = flags.engine.options();
            let mut job = Job::open(&model, &data, flags.backend, &backend_options, &options)?;
            note(format_args!("backend: {}", job.reason));
            let report = augment(&job.dataset, &mut job.model, &options)?;
            writeln!(
                out,
                "augmented {} -> {}: {} observed + {} counterfactual transitions ({} records copied, {} model rows) \
                 in {:.2} s, {:.0} transitions/s, backend {}",
                data.display(),
                report.output.display(),
                report.observed,
                report.counterfactuals,
                report.records_copied,
                report.model_rows,
                report.seconds,
                (report.observed + report.counterfactuals) as f64 / report.seconds.max(1e-9),
                report.backend
            )?;
        }
        Command::Bench { model, batch, backend, seconds, json, export_json, engine } => {
            let info = ModelInfo::read(&model)?;
            if let Some(path) = &export_json {
                dataset::check_destination(path, &[&model])?;
            }
            let report = bench::run(&info, &backend, &engine.options(), &batch, seconds)?;
            if json || export_json.is_some() {
                let text = serde_json::to_string_pretty(&report)?;
                if let Some(path) = &export_json {
                    dataset::write_whole(path, &[&model], format!("{text}\n").as_bytes())?;
                }
                if json {
                    writeln!(out, "{text}")?;
                }
            }
            if !json {
                writeln!(out, "{report}")?;
            }
        }
        Command::Eval { policy, data, env, episodes, parallel, seed, noise, json, backend, engine } => {
            let options = EngineFlags { threads: engine.threads.or(Some(1)), ..engine }.options();
            let mut policy = Policy::load_with(&policy, backend, &options)?;
            let online = eval::Online { env, parallel, episodes, seed, noise, stop: Default::default() };
            let evaluation = eval::evaluate(&mut policy, data.as_deref(), &online)?;
            if json {
                writeln!(out, "{}", serde_json::to_string_pretty(&evaluation)?)?;
            } else {
                match evaluation {
                    eval::Evaluation::Offline(report) => {
                        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
                        writeln!(
                            out,
                            "{}: {} transitions, agreement with logged actions {}, mean max Q {}, mean Q of logged actions {}",
                            data.as_deref().unwrap_or(Path::new("")).display(),
                            report.transitions,
                            f(report.agreement),
                            f(report.mean_max_q),
                            f(report.mean_logged_q)
                        )?;
                        writeln!(out, "policy action mean {:.4?}, std {:.4?}", report.policy_action_mean, report.policy_action_std)?;
                        writeln!(out, "logged action mean {:.4?}", report.logged_action_mean)?;
                    }
                    eval::Evaluation::Online(report) => {
                        writeln!(
                            out,
                            "{}: {} episodes ({} in parallel), return mean {:.3} std {:.3} median {:.3} min {:.3} max {:.3}; \
                             {} environment steps in {:.2} s ({:.0} steps/s), noise {}",
                            report.env,
                            report.episodes,
                            report.parallel,
                            report.mean,
                            report.std,
                            report.median,
                            report.min,
                            report.max,
                            report.env_steps,
                            report.seconds,
                            report.steps_per_second,
                            report.noise
                        )?;
                    }
                }
            }
        }
        Command::Inspect { file, json } => {
            let report = inspect(&file)?;
            if json {
                writeln!(out, "{}", serde_json::to_string_pretty(&report).context("serialising the report")?)?;
            } else {
                writeln!(out, "{report}")?;
            }
        }
    }
    // What is still buffered, so that a failed write is reported rather than lost at exit.
    out.flush()?;
    Ok(())
}

/// The system allocator, except that running out of memory (under `ulimit -v`, say) ends the
/// run as an error does, with a message, exit status 1 and no partial output, instead of the
/// default abort, which would leave the temporary file behind.
struct Allocator;

// SAFETY: every call is the system allocator's; only a failed one changes what happens.
unsafe impl std::alloc::GlobalAlloc for Allocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        let p = unsafe { std::alloc::System.alloc(layout) };
        if p.is_null() {
            out_of_memory(layout.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        let p = unsafe { std::alloc::System.alloc_zeroed(layout) };
        if p.is_null() {
            out_of_memory(layout.size());
        }
        p
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, size: usize) -> *mut u8 {
        let p = unsafe { std::alloc::System.realloc(ptr, layout, size) };
        if p.is_null() {
            out_of_memory(size);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Allocator = Allocator;

/// Reports an allocation that failed and ends the process, allocating nothing on the way: the
/// message is formatted on the stack, and the temporary output removed by path.
fn out_of_memory(size: usize) -> ! {
    let mut message = [0u8; 192];
    let mut cursor = std::io::Cursor::new(&mut message[..]);
    let _ = writeln!(cursor, "error: out of memory: an allocation of {size} bytes failed; nothing was written");
    let len = cursor.position() as usize;
    // SAFETY: writes `len` initialised bytes to standard error, then ends the process at once.
    unsafe {
        libc::write(2, message.as_ptr().cast(), len);
        if let Some(held) = dataset::try_remove_partials() {
            std::mem::forget(held);
        }
        libc::_exit(1)
    }
}

/// On a signal that ends the process (SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1, SIGUSR2,
/// SIGALRM), removes the temporary file of an output being written, then ends the process as
/// the signal would have. SIGXFSZ is ignored: a write past the file-size limit (`ulimit -f`)
/// then fails with EFBIG, which the writer reports and cleans up after as any failed write.
fn clean_up_on_signals() {
    use signal_hook::consts::{SIGALRM, SIGHUP, SIGINT, SIGQUIT, SIGTERM, SIGUSR1, SIGUSR2, SIGXFSZ};
    // SAFETY: setting a signal's disposition to ignored, before any other thread runs.
    unsafe { libc::signal(SIGXFSZ, libc::SIG_IGN) };
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1, SIGUSR2, SIGALRM])
    else {
        return;
    };
    std::thread::spawn(move || {
        if let Some(signal) = signals.forever().next() {
            // Held until the end, so that no output is committed after its removal.
            let _held = dataset::remove_partials();
            let _ = signal_hook::low_level::emulate_default_handler(signal);
            std::process::exit(128 + signal);
        }
    });
}

fn main() -> ExitCode {
    clean_up_on_signals();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        // The reader of standard output went away (`| head`): stop quietly, as ripgrep does.
        Err(e) if e.chain().any(|c| c.downcast_ref::<std::io::Error>().is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)) => {
            ExitCode::SUCCESS
        }
        Err(e) => {
            note(format_args!("error: {e:#}"));
            ExitCode::FAILURE
        }
    }
}
