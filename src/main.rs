//! The `ctdg-infer` command line: a thin layer over the library. Flags are parsed here and
//! resolved into built objects (dataset, model, engine, options) in one place, `main`.
use std::{
    io::IsTerminal,
    path::{Path, PathBuf},
    process::ExitCode,
};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use ctdg_infer::{
    augment::{augment, AugmentOptions},
    backend::{self, BackendChoice, BackendOptions},
    bench, envs, eval,
    dataset::Dataset,
    inspect::inspect,
    model::{CounterfactualModel, ModelInfo},
    policy::Policy,
};

#[derive(Parser)]
#[command(name = "ctdg-infer", version, about = "Counterfactual data generation for offline RL: run CTDG models on MCAP datasets")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct BackendFlags {
    /// auto (ONNX Runtime on CUDA if it registers, else tract), ort, ort-cuda, ort-cpu, tract, or
    /// dense (graphs that are one chain of dense layers, such as the policies).
    #[arg(long, default_value = "auto")]
    backend: BackendChoice,
    /// ONNX Runtime shared library (otherwise ORT_DYLIB_PATH, the Python wheel, the system).
    #[arg(long, value_name = "PATH")]
    ort_lib: Option<PathBuf>,
    /// Intra-op threads for ONNX Runtime.
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Subcommand)]
enum Command {
    /// Augment a dataset with counterfactual transitions (thesis Algorithm 2).
    Augment {
        model: PathBuf,
        data: PathBuf,
        /// Output file [default: DATA with `.augmented.mcap` in place of `.mcap`].
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// The dataset grows by this factor: FACTOR - 1 counterfactuals per transition.
        #[arg(long, default_value_t = 4)]
        factor: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Model rows per batch.
        #[arg(long, default_value_t = 4096)]
        batch: usize,
        #[command(flatten)]
        backend: BackendFlags,
    },
    /// Inference throughput per backend and batch size, against the measured GEMM ceiling.
    Bench {
        model: PathBuf,
        /// Batch sizes, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8,64,512,4096")]
        batch: Vec<usize>,
        /// `all` (every backend that opens here) or a comma-separated list.
        #[arg(long, default_value = "all")]
        backend: String,
        /// Seconds of timed runs per backend and batch size, after a warm-up.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        #[arg(long, value_name = "PATH")]
        ort_lib: Option<PathBuf>,
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Evaluate a policy: rollouts in a native environment, or offline on a dataset.
    Eval {
        policy: PathBuf,
        /// Evaluate offline on this dataset's logged transitions instead of by rollouts.
        data: Option<PathBuf>,
        /// Native environment: acrobot or diabetes [default: the policy's `ctdg.env`].
        #[arg(long)]
        env: Option<String>,
        #[arg(long, default_value_t = 1000)]
        episodes: u64,
        /// Environments stepped together, the policy batched across them.
        #[arg(long, default_value_t = 256)]
        parallel: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Observation noise, `none` or `observation:normal:MEAN:STD` [default: the policy's `ctdg.noise`].
        #[arg(long)]
        noise: Option<String>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// tract (default for policies), ort-cpu, ort-cuda, ort, auto.
        #[arg(long, default_value = "tract")]
        backend: BackendChoice,
        #[arg(long, value_name = "PATH")]
        ort_lib: Option<PathBuf>,
        #[arg(long)]
        threads: Option<usize>,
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

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Augment { model, data, output, factor, seed, batch, backend: flags } => {
            let output = output.unwrap_or_else(|| default_output(&data));
            let options = AugmentOptions { output, factor, seed, batch, progress: std::io::stderr().is_terminal() };
            let dataset = Dataset::open(&data)?;
            let info = ModelInfo::read(&model)?;
            let spec = info.spec()?;
            // Refuse a mismatched model before spending time on loading an engine.
            dataset.spec.check_model(&spec)?;
            let backend_options = BackendOptions { ort_lib: flags.ort_lib, threads: flags.threads, fixed_batch: None, outputs: Vec::new() };
            let selection = backend::open(flags.backend, &info, &backend_options)?;
            eprintln!("backend: {}", selection.reason);
            let mut model = CounterfactualModel::new(info, spec, selection.engine)?;
            let report = augment(&dataset, &mut model, &options)?;
            println!(
                "augmented {} -> {}: {} observed + {} counterfactual transitions ({} records copied) in {:.2} s, \
                 {:.0} transitions/s, backend {}",
                data.display(),
                report.output.display(),
                report.observed,
                report.counterfactuals,
                report.records_copied,
                report.seconds,
                (report.observed + report.counterfactuals) as f64 / report.seconds.max(1e-9),
                report.backend
            );
        }
        Command::Bench { model, batch, backend, seconds, json, ort_lib, threads } => {
            let options = BackendOptions { ort_lib, threads, fixed_batch: None, outputs: Vec::new() };
            let info = ModelInfo::read(&model)?;
            let all = backend == "all";
            let choices: Vec<BackendChoice> = if all {
                vec![BackendChoice::Tract, BackendChoice::Dense, BackendChoice::OrtCpu, BackendChoice::OrtCuda]
            } else {
                backend.split(',').map(|b| b.parse().map_err(anyhow::Error::msg)).collect::<Result<_>>()?
            };
            let cpu: Vec<BackendChoice> =
                choices.iter().copied().filter(|c| matches!(c, BackendChoice::Tract | BackendChoice::OrtCpu)).collect();
            let ceiling = bench::ceiling(if cpu.is_empty() { &[BackendChoice::Tract] } else { &cpu }, &options)?;
            let mut rows = Vec::new();
            let mut skipped = Vec::new();
            for choice in choices {
                for &b in &batch {
                    match bench::measure(&info, choice, &options, b, seconds) {
                        Ok(m) => rows.push(m),
                        // With `all`, a backend that cannot open here is reported, not fatal.
                        Err(e) if all => {
                            skipped.push(format!("{choice}: {e}"));
                            break;
                        }
                        Err(e) => return Err(e.into()),
                    }
                }
            }
            if json {
                let report = serde_json::json!({
                    "model": model, "flops_per_row": info.flops_per_row, "ceiling": ceiling,
                    "results": rows.iter().map(|m| {
                        let gflops = m.gflops(info.flops_per_row);
                        serde_json::json!({"measurement": m, "gflops": gflops, "share_of_ceiling": gflops / ceiling.gflops})
                    }).collect::<Vec<_>>(),
                    "skipped": skipped,
                });
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("GEMM ceiling: {:.1} GFLOP/s ({})", ceiling.gflops, ceiling.how);
                println!("model: {} ({:.3} MFLOP per row)", model.display(), info.flops_per_row as f64 * 1e-6);
                println!("{:9} {:>6} {:>12} {:>12} {:>12} {:>9} {:>7}", "backend", "batch", "median", "p99", "rows/s", "GFLOP/s", "share");
                for m in &rows {
                    let gflops = m.gflops(info.flops_per_row);
                    println!(
                        "{:9} {:>6} {:>9.1} µs {:>9.1} µs {:>12.0} {:>9.2} {:>6.1}%",
                        m.backend, m.batch, m.median_us, m.p99_us, m.rows_per_second, gflops, 100.0 * gflops / ceiling.gflops
                    );
                }
                for s in skipped {
                    println!("skipped {s}");
                }
            }
        }
        Command::Eval { policy, data, env, episodes, parallel, seed, noise, json, backend, ort_lib, threads } => {
            let options = BackendOptions { ort_lib, threads: threads.or(Some(1)), fixed_batch: None, outputs: Vec::new() };
            let mut policy = Policy::load_with(&policy, backend, &options)?;
            if let Some(data) = data {
                let dataset = Dataset::open(&data)?;
                let report = eval::offline(&mut policy, &dataset, 4096)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&report)?);
                } else {
                    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
                    println!(
                        "{}: {} transitions, agreement with logged actions {}, mean max Q {}, mean Q of logged actions {}",
                        data.display(),
                        report.transitions,
                        f(report.agreement),
                        f(report.mean_max_q),
                        f(report.mean_logged_q)
                    );
                    println!("policy action mean {:.4?}, std {:.4?}", report.policy_action_mean, report.policy_action_std);
                    println!("logged action mean {:.4?}", report.logged_action_mean);
                }
                return Ok(());
            }
            let env_name = env.unwrap_or_else(|| policy.spec().env.clone());
            let noise = eval::Noise::parse(noise.as_deref().unwrap_or(&policy.spec().noise))?;
            let mut envs = envs::make(&env_name, parallel)?;
            let report = eval::rollouts(&mut policy, envs.as_mut(), &eval::RolloutOptions { episodes, seed, noise })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!(
                    "{}: {} episodes ({} in parallel), return mean {:.3} std {:.3} min {:.3} max {:.3}; \
                     {} environment steps in {:.2} s ({:.0} steps/s), noise {}",
                    report.env,
                    report.episodes,
                    report.parallel,
                    report.mean,
                    report.std,
                    report.min,
                    report.max,
                    report.env_steps,
                    report.seconds,
                    report.steps_per_second,
                    report.noise
                );
            }
        }
        Command::Inspect { file, json } => {
            let report = inspect(&file)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report).context("serialising the report")?);
            } else {
                println!("{report}");
            }
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
