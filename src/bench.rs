//! `ctdg-infer bench`: inference throughput per backend and batch size, against this
//! machine's float32 peak and the best matrix product its engines reach. It knows models and
//! engines, not MCAP.
//!
//! Two references, and a model's share of each is `rows/s × flops per row / reference`, its
//! work per row being [`ModelInfo::flops_per_row`] (its matrix products):
//! - [`peak`], the theoretical float32 peak computed from the CPU: cores × clock × FMA units ×
//!   vector lanes × 2 FLOPs. The cores are the physical ones the run's threads can use
//!   ([`cores_for`]: two hardware threads of one core share its units). The lanes come from
//!   the instruction set (cpuid: AVX-512F, AVX2 and FMA), the clock from cpuid leaf 0x16 or,
//!   where a hypervisor leaves it empty, the kernel's `cpu MHz`, and the FMA units per core
//!   from a short probe of independent FMAs at that width, rounded to a whole unit. No engine
//!   on the CPU can exceed it. In a comparison the probe runs again in every turn and its
//!   fastest round is kept ([`Reference::peak`]); where a model's fastest run needs a faster
//!   clock than any round saw (a round in a moment the host slowed), the clock rises to it, so
//!   that no share of the peak exceeds 100 % either.
//! - [`Reference::ceiling`], the best measured: an ONNX graph of matrix products, `y = x · W_1 ··· W_8`
//!   with x [4096, 512] and each W [512, 512] (17.2 GFLOP a run), is written to a temporary
//!   file and run on every CPU backend available for [`CEILING_SECONDS`], then once in every
//!   turn of the models' runs ([`Reference`]); each backend's GFLOP/s in its fastest run is
//!   kept. A model's rate is its mean over many runs: on a VM whose host's load drifts for
//!   seconds at a time, the product's mean over one stretch could land in a slow one and put a
//!   model above it. Where a model's own fastest run is faster still, that run is the ceiling
//!   (and the report says so), so that no share of it exceeds 100 %. The products are a chain
//!   of the counterfactual models' trunk width, not one product: an engine that runs a chain
//!   block of rows by block keeps the values between
//!   its products in cache, as it does in a model, where one product alone streams its input
//!   and output through memory, and a model could outrun it.
//!
//! [`measure`] times one backend; [`compare`] times several at one batch size in turns, so that
//! figures printed side by side were taken alike; [`shares`] puts a figure against both
//! references; [`run`] is the command: every backend asked for at every batch size, in turns,
//! as a [`Report`] that prints as the command's table or serialises to its JSON.
//!
//! ```
//! use ctdg_infer::{backend::{BackendChoice, BackendOptions}, bench, onnx::ModelInfo};
//!
//! let info = ModelInfo::read("models/acrobot/s-ctdg.onnx".as_ref())?;
//! let options = BackendOptions::default();
//! let peak = bench::peak(2);
//! let ceiling = bench::Reference::measure(&[BackendChoice::Dense], &options)?.ceiling();
//! let row = bench::measure(&info, BackendChoice::Dense, &options, 512, 0.2)?;
//! let (of_peak, of_ceiling) = bench::shares(&row, info.flops_per_row, &peak, &ceiling);
//! // A share of the peak where the clock is known; both none for a GPU's rows.
//! println!("{:.0} rows/s, {of_peak:?} of the peak, {of_ceiling:?} of the best MatMul", row.rows_per_second);
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{
    fmt,
    io::Write as _,
    path::Path,
    str::FromStr,
    time::{Duration, Instant},
};

use prost::Message;
use serde::Serialize;

use crate::{
    backend::{self, BackendChoice, BackendOptions, Input, Output},
    error::{Error, Result},
    contract::StateShape,
    model::CounterfactualModel,
    onnx::{Dim, ModelInfo},
};

/// Seconds each backend spends on the ceiling's matrix product.
pub const CEILING_SECONDS: f64 = 1.5;
const CEILING_M: usize = 4096;
const CEILING_K: usize = 512;
/// Products in the ceiling's chain.
const CEILING_DEPTH: usize = 8;

/// The measured float32 GEMM ceiling: the best backend's fastest run of the product, or a
/// model's own fastest run where that was faster still.
#[derive(Debug, Clone, Serialize)]
pub struct Ceiling {
    pub gflops: f64,
    /// The backend that reached it, and every backend's figure on the product.
    pub best: &'static str,
    pub per_backend: Vec<(&'static str, f64)>,
    /// The fastest run of a model (its matrix products' GFLOP/s) where it beat every run of
    /// the product; it is then the ceiling.
    pub model_run: Option<ModelRun>,
    pub how: String,
}

/// A model's fastest run on one backend at one batch size, as a matrix-product rate.
#[derive(Debug, Clone, Serialize)]
pub struct ModelRun {
    pub backend: &'static str,
    pub batch: usize,
    pub gflops: f64,
}

/// One backend at one batch size.
#[derive(Debug, Clone, Serialize)]
pub struct Measurement {
    pub backend: &'static str,
    pub batch: usize,
    pub runs: usize,
    pub median_us: f64,
    pub p99_us: f64,
    /// The fastest run.
    pub fastest_us: f64,
    /// Rows over the total time of the timed runs.
    pub rows_per_second: f64,
}

impl Measurement {
    /// GFLOP/s at the mean rate.
    pub fn gflops(&self, flops_per_row: u64) -> f64 {
        self.rows_per_second * flops_per_row as f64 * 1e-9
    }

    /// GFLOP/s in the fastest run, at least [`Measurement::gflops`].
    pub fn fastest_gflops(&self, flops_per_row: u64) -> f64 {
        // In f64: the product of a huge declared count and a batch would wrap in u64.
        self.batch as f64 * flops_per_row as f64 * 1e-3 / self.fastest_us
    }

    /// Whether the rows ran on a GPU, whose rate is no share of the CPU's references.
    pub fn on_gpu(&self) -> bool {
        self.backend == "ort-cuda"
    }

    /// Whether the rows are a share of the CPU's references: on the CPU, of a model whose
    /// FLOPs are counted.
    fn of_the_cpu(&self, flops_per_row: u64) -> bool {
        !self.on_gpu() && flops_per_row > 0
    }
}

/// `m`'s GFLOP/s as shares of the peak and of the ceiling, both references of this CPU: none
/// of the peak where the clock is unknown (the peak is then 0), and none of either for a GPU's
/// rows or for a model whose FLOPs are not counted (`flops_per_row` 0).
pub fn shares(m: &Measurement, flops_per_row: u64, peak: &Peak, ceiling: &Ceiling) -> (Option<f64>, Option<f64>) {
    if !m.of_the_cpu(flops_per_row) {
        return (None, None);
    }
    let gflops = m.gflops(flops_per_row);
    ((peak.gflops > 0.0).then(|| gflops / peak.gflops), Some(gflops / ceiling.gflops))
}

/// The theoretical float32 peak of the cores an engine runs on (see the module documentation).
#[derive(Debug, Clone, Serialize)]
pub struct Peak {
    pub gflops: f64,
    pub cores: usize,
    pub ghz: f64,
    pub fma_units: u32,
    pub lanes: u32,
    /// The widest float32 instruction set: `avx512f`, `avx2+fma`, or `sse2` (no FMA: a
    /// multiply and an add count as one FMA unit).
    pub isa: &'static str,
    pub how: String,
}

/// The physical cores that `threads` threads of this process can run on: at most the distinct
/// cores (package and core id, from sysfs) of the CPUs in its affinity, as two hardware
/// threads of one core share its FMA units; the CPUs available ([`backend::cores`]) where the
/// affinity or the topology cannot be read.
pub fn cores_for(threads: usize) -> usize {
    let cpus: Vec<usize> = {
        // SAFETY: a zeroed cpu_set_t is an empty set, filled by the call for this process.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        if unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) } == 0 {
            (0..libc::CPU_SETSIZE as usize).filter(|&cpu| unsafe { libc::CPU_ISSET(cpu, &set) }).collect()
        } else {
            Vec::new()
        }
    };
    threads.min(physical_cores(Path::new("/sys/devices/system/cpu"), &cpus).unwrap_or_else(backend::cores)).max(1)
}

/// The distinct (package, core) of `cpus` under a sysfs CPU folder, or `None` where one is
/// not there to read.
fn physical_cores(sysfs: &Path, cpus: &[usize]) -> Option<usize> {
    let read = |cpu: usize, file: &str| std::fs::read_to_string(sysfs.join(format!("cpu{cpu}/topology/{file}"))).ok();
    let cores: Option<std::collections::BTreeSet<(String, String)>> =
        cpus.iter().map(|&cpu| Some((read(cpu, "physical_package_id")?, read(cpu, "core_id")?))).collect();
    cores.map(|c| c.len()).filter(|&n| n > 0)
}

/// Computes the peak for `cores` cores (see the module documentation).
pub fn peak(cores: usize) -> Peak {
    PeakProbe::new(cores).peak(None)
}

/// What a peak is computed from, refined while a comparison runs: the clock the CPU reports,
/// and the fastest of the FMA probe's rounds so far, one more in every turn ([`Reference`]), so
/// that the probe sees the machine in the moments the models do (a VM's host can slow it by
/// half for seconds, and a peak from one slow moment would put a model above it).
#[derive(Debug, Clone)]
struct PeakProbe {
    cores: usize,
    isa: &'static str,
    lanes: u32,
    mhz: f64,
    clock_from: &'static str,
    /// FMAs per second on one core in the fastest round.
    rate: Option<f64>,
    /// The iterations of a round in a turn: a fifth of the first rounds', about 20 ms.
    turn_iters: u64,
}

impl PeakProbe {
    /// The probe's first rounds: the best of three of at least 0.1 s each (the others may
    /// have shared the core), their iterations doubled from a short round until one lasts that long.
    fn new(cores: usize) -> PeakProbe {
        let (isa, lanes) = widest_fma();
        let (mhz, clock_from) = clock_mhz();
        let (mut iters, mut rate, mut rounds) = (100_000u64, None, 0);
        while rounds < 3 {
            match fma_round(iters) {
                None => break,
                Some((_, seconds)) if seconds < 0.1 => iters *= 2,
                Some((fmas, _)) => {
                    rate = Some(fmas.max(rate.unwrap_or(0.0)));
                    rounds += 1;
                }
            }
        }
        PeakProbe { cores, isa, lanes, mhz, clock_from, rate, turn_iters: (iters / 5).max(1) }
    }

    /// One more round, shorter: a round can only understate the rate, so the fastest is kept.
    fn sample(&mut self) {
        if let Some((fmas, _)) = fma_round(self.turn_iters) {
            self.rate = Some(fmas.max(self.rate.unwrap_or(0.0)));
        }
    }

    /// The peak, at least the rate of `model_run`, the fastest model run on this CPU: the clock
    /// rises to what it needs, as it does to the probe's.
    fn peak(&self, model_run: Option<&ModelRun>) -> Peak {
        let (cores, isa, lanes, ghz) = (self.cores, self.isa, self.lanes, self.mhz * 1e-3);
        // One or two units (no x86 core has more vector FMA pipes), told apart at 1.5 FMAs per
        // reported cycle, which a turbo above the reported clock cannot reach with one unit; the
        // clock then rises to what the probe saw if that is higher, so the peak is never below
        // what an FMA loop reaches.
        let (fma_units, mut ghz) = match self.rate {
            Some(rate) if ghz > 0.0 => {
                let units = if rate / (ghz * 1e9) > 1.5 { 2.0 } else { 1.0 };
                (units as u32, ghz.max(rate / units * 1e-9))
            }
            Some(rate) => (1, rate * 1e-9),
            None => (1, ghz),
        };
        let flops_per_cycle = cores as f64 * f64::from(fma_units) * f64::from(lanes) * 2.0;
        // Where the clock is known: with none, the peak stays unknown (0), not a model's rate.
        let raised = model_run.filter(|run| ghz > 0.0 && run.gflops > flops_per_cycle * ghz).map_or(String::new(), |run| {
            ghz = run.gflops / flops_per_cycle;
            format!(", raised to what the model's fastest run ({}, batch {}) needs", run.backend, run.batch)
        });
        let probe_text = self.rate.map_or("no probe at this width".to_string(), |r| format!("{:.2} G {isa} FMAs/s on one core", r * 1e-9));
        let how = format!(
            "{cores} core(s) x {ghz:.2} GHz x {fma_units} FMA unit(s) x {lanes} lanes ({isa}) x 2; clock from {}{raised}, FMA units from a probe ({probe_text})",
            self.clock_from
        );
        Peak { gflops: flops_per_cycle * ghz, cores, ghz, fma_units, lanes, isa, how }
    }
}

/// The clock in MHz and where it was read: cpuid leaf 0x16's maximum, else the highest
/// `cpu MHz` of `/proc/cpuinfo`; 0 when neither says, and the peak is then unknown.
fn clock_mhz() -> (f64, &'static str) {
    #[cfg(target_arch = "x86_64")]
    {
        // Leaf 0x16 is read only where leaf 0 says it exists.
        let max = std::arch::x86_64::__cpuid(0).eax;
        if max >= 0x16 {
            let leaf = std::arch::x86_64::__cpuid(0x16);
            if leaf.ebx > 0 {
                return (f64::from(leaf.ebx), "cpuid leaf 0x16");
            }
        }
    }
    let mhz = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| {
            text.lines()
                .filter(|l| l.starts_with("cpu MHz"))
                .filter_map(|l| l.split(':').nth(1)?.trim().parse::<f64>().ok())
                .max_by(f64::total_cmp)
        })
        .unwrap_or(0.0);
    let from = if cfg!(target_arch = "x86_64") { "/proc/cpuinfo (cpuid leaf 0x16 is empty)" } else { "/proc/cpuinfo" };
    (mhz, from)
}

/// The widest float32 FMA this CPU has and its lanes.
fn widest_fma() -> (&'static str, u32) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return ("avx512f", 16);
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return ("avx2+fma", 8);
        }
    }
    ("sse2", 4)
}

/// How many of [`widest_fma`]'s FMAs one core retires per second in a round of `iters`
/// iterations, and the round's seconds: in more independent chains than any x86 core's FMA
/// latency times its units (4 cycles x 2 on Intel, 5 x 2 on AMD's 256-bit) and fewer than its
/// registers, 24 of the 32 AVX-512 registers, 12 of the 16 AVX2 ones. None without FMA.
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
fn fma_round(iters: u64) -> Option<(f64, f64)> {
    #[cfg(target_arch = "x86_64")]
    {
        let round = |chains: u64, run: &dyn Fn(u64)| {
            run(1000); // warm up to the frequency this width runs at
            let t = Instant::now();
            run(iters);
            let seconds = t.elapsed().as_secs_f64();
            ((iters * chains) as f64 / seconds, seconds)
        };
        match widest_fma().0 {
            // SAFETY: the CPU has AVX-512F, as widest_fma checked.
            "avx512f" => return Some(round(24, &|n| unsafe { probe::avx512(n) })),
            // SAFETY: the CPU has AVX2 and FMA, as widest_fma checked.
            "avx2+fma" => return Some(round(12, &|n| unsafe { probe::avx2(n) })),
            _ => {}
        }
    }
    None
}

/// FMA loops in assembly, so that what is counted is exactly the instructions issued: the
/// compiler merges identical chains and spills accumulators, and either would halve the count.
#[cfg(target_arch = "x86_64")]
mod probe {
    use std::arch::asm;

    /// `iters` rounds of 24 independent FMAs on 16 lanes (zmm0-23; zmm30 and zmm31 the operands).
    #[target_feature(enable = "avx512f")]
    pub(super) fn avx512(iters: u64) {
        // SAFETY: only the named registers and flags are written; nothing in memory is touched.
        unsafe {
            asm!(
            "vxorps xmm30, xmm30, xmm30",
            "vxorps xmm31, xmm31, xmm31",
            "2:",
            "vfmadd231ps zmm0, zmm30, zmm31",
            "vfmadd231ps zmm1, zmm30, zmm31",
            "vfmadd231ps zmm2, zmm30, zmm31",
            "vfmadd231ps zmm3, zmm30, zmm31",
            "vfmadd231ps zmm4, zmm30, zmm31",
            "vfmadd231ps zmm5, zmm30, zmm31",
            "vfmadd231ps zmm6, zmm30, zmm31",
            "vfmadd231ps zmm7, zmm30, zmm31",
            "vfmadd231ps zmm8, zmm30, zmm31",
            "vfmadd231ps zmm9, zmm30, zmm31",
            "vfmadd231ps zmm10, zmm30, zmm31",
            "vfmadd231ps zmm11, zmm30, zmm31",
            "vfmadd231ps zmm12, zmm30, zmm31",
            "vfmadd231ps zmm13, zmm30, zmm31",
            "vfmadd231ps zmm14, zmm30, zmm31",
            "vfmadd231ps zmm15, zmm30, zmm31",
            "vfmadd231ps zmm16, zmm30, zmm31",
            "vfmadd231ps zmm17, zmm30, zmm31",
            "vfmadd231ps zmm18, zmm30, zmm31",
            "vfmadd231ps zmm19, zmm30, zmm31",
            "vfmadd231ps zmm20, zmm30, zmm31",
            "vfmadd231ps zmm21, zmm30, zmm31",
            "vfmadd231ps zmm22, zmm30, zmm31",
            "vfmadd231ps zmm23, zmm30, zmm31",
            "dec {n}",
            "jnz 2b",
            n = inout(reg) iters.max(1) => _,
            out("zmm30") _, out("zmm31") _, out("zmm0") _, out("zmm1") _, out("zmm2") _, out("zmm3") _, out("zmm4") _, out("zmm5") _, out("zmm6") _, out("zmm7") _, out("zmm8") _, out("zmm9") _, out("zmm10") _, out("zmm11") _, out("zmm12") _, out("zmm13") _, out("zmm14") _, out("zmm15") _, out("zmm16") _, out("zmm17") _, out("zmm18") _, out("zmm19") _, out("zmm20") _, out("zmm21") _, out("zmm22") _, out("zmm23") _,
            options(nostack, nomem),
            );
        }
    }

    /// `iters` rounds of 12 independent FMAs on 8 lanes (ymm0-11; ymm14 and ymm15 the operands).
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn avx2(iters: u64) {
        // SAFETY: only the named registers and flags are written; nothing in memory is touched.
        unsafe {
            asm!(
            "vxorps ymm14, ymm14, ymm14",
            "vxorps ymm15, ymm15, ymm15",
            "2:",
            "vfmadd231ps ymm0, ymm14, ymm15",
            "vfmadd231ps ymm1, ymm14, ymm15",
            "vfmadd231ps ymm2, ymm14, ymm15",
            "vfmadd231ps ymm3, ymm14, ymm15",
            "vfmadd231ps ymm4, ymm14, ymm15",
            "vfmadd231ps ymm5, ymm14, ymm15",
            "vfmadd231ps ymm6, ymm14, ymm15",
            "vfmadd231ps ymm7, ymm14, ymm15",
            "vfmadd231ps ymm8, ymm14, ymm15",
            "vfmadd231ps ymm9, ymm14, ymm15",
            "vfmadd231ps ymm10, ymm14, ymm15",
            "vfmadd231ps ymm11, ymm14, ymm15",
            "dec {n}",
            "jnz 2b",
            n = inout(reg) iters.max(1) => _,
            out("ymm14") _, out("ymm15") _, out("ymm0") _, out("ymm1") _, out("ymm2") _, out("ymm3") _, out("ymm4") _, out("ymm5") _, out("ymm6") _, out("ymm7") _, out("ymm8") _, out("ymm9") _, out("ymm10") _, out("ymm11") _,
            options(nostack, nomem),
            );
        }
    }
}

/// The ceiling's graph, `y [batch, K] = x [batch, K] · W_1 ··· W_DEPTH`, each W [K, K], as
/// ONNX bytes. The Ws are distinct, as a model's layers are, and fixed pseudo-random data of
/// variance 1 / K, so that no kernel can take a shortcut on zeros and the values keep their
/// scale from product to product.
fn matmul_model() -> Vec<u8> {
    use crate::onnx::pb;
    let value = |name: &str| pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            tensor_type: Some(pb::TensorTypeProto {
                elem_type: 1,
                shape: Some(pb::TensorShapeProto {
                    dim: vec![
                        pb::Dimension { dim_value: None, dim_param: Some("batch".into()) },
                        pb::Dimension { dim_value: Some(CEILING_K as i64), dim_param: None },
                    ],
                }),
            }),
        }),
    };
    let mut seed = 0x2545_F491_4F6C_DD1Du64;
    let scale = (12.0 / CEILING_K as f32).sqrt();
    let mut weight = |name: String| pb::TensorProto {
        dims: vec![CEILING_K as i64, CEILING_K as i64],
        data_type: 1,
        name,
        raw_data: (0..CEILING_K * CEILING_K)
            .flat_map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                (((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * scale).to_le_bytes()
            })
            .collect(),
        ..Default::default()
    };
    let name = |i: usize| match i {
        0 => "x".to_string(),
        i if i == CEILING_DEPTH => "y".to_string(),
        i => format!("h{i}"),
    };
    let node = |i: usize| pb::NodeProto {
        input: vec![name(i), format!("w{i}")],
        output: vec![name(i + 1)],
        op_type: "MatMul".into(),
        ..Default::default()
    };
    let model = pb::ModelProto {
        ir_version: 8,
        producer_name: "ctdg-infer bench".into(),
        graph: Some(pb::GraphProto {
            node: (0..CEILING_DEPTH).map(node).collect(),
            name: "gemm-ceiling".into(),
            initializer: (0..CEILING_DEPTH).map(|i| weight(format!("w{i}"))).collect(),
            input: vec![value("x")],
            output: vec![value("y")],
            value_info: Vec::new(),
        }),
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
        metadata_props: Vec::new(),
    };
    model.encode_to_vec()
}

/// The ceiling's product, open on each CPU backend that can run it, with the times of its runs
/// so far: measured for [`CEILING_SECONDS`] first, then once more in every turn of
/// [`compare`], so that it also sees the machine in the moments the models do; and the peak's
/// FMA probe, sampled likewise.
pub struct Reference {
    /// The product's FLOPs per row of x.
    flops_per_row: u64,
    trials: Vec<Trial>,
    threads: usize,
    /// The fastest model run [`compare`] has seen on a CPU backend.
    model_run: Option<ModelRun>,
    probe: PeakProbe,
}

impl Reference {
    /// Opens the product on each of `backends` that can open it (at least one must) and runs
    /// each for [`CEILING_SECONDS`], after the peak's first probe of the cores `options`' threads
    /// run on ([`cores_for`]).
    pub fn measure(backends: &[BackendChoice], options: &BackendOptions) -> Result<Reference> {
        let probe = PeakProbe::new(cores_for(options.threads()));
        // The graph's file, of a name no other process has, removed however opening ends: the
        // engines hold the graph once open.
        let dir = std::env::temp_dir();
        let mut scratch = tempfile::Builder::new().prefix("ctdg-gemm-ceiling-").suffix(".onnx").tempfile_in(&dir).map_err(Error::io(&dir))?;
        scratch.write_all(&matmul_model()).map_err(Error::io(scratch.path()))?;
        let info = ModelInfo::read(scratch.path())?;
        let (mut trials, mut refusals) = (Vec::new(), Vec::new());
        for &choice in backends {
            match Trial::open(&info, choice, options, CEILING_M) {
                Ok(trial) => trials.push(trial),
                Err(e) => refusals.push(format!("{choice}: {e}")),
            }
        }
        drop(scratch);
        if trials.is_empty() {
            return Err(Error::Usage(format!(
                "no backend could run the GEMM ceiling's matrix product ({})",
                refusals.join("; ")
            )));
        }
        for trial in &mut trials {
            trial.run_for(CEILING_SECONDS)?;
        }
        Ok(Reference { flops_per_row: info.flops_per_row, trials, threads: options.threads(), model_run: None, probe })
    }

    /// One more timed run on every backend, and one more round of the probe.
    fn sample(&mut self) -> Result<()> {
        self.probe.sample();
        self.trials.iter_mut().try_for_each(Trial::record)
    }

    /// The peak from the probe's fastest round, or from the model's fastest run where that
    /// needs a faster clock: a model's rate is never above its fastest run, so no share of the
    /// peak exceeds 1 either.
    pub fn peak(&self) -> Peak {
        self.probe.peak(self.model_run.as_ref())
    }

    /// Keeps `m`'s fastest run if it is the fastest model run on a CPU backend so far.
    fn saw(&mut self, m: &Measurement, flops_per_row: u64) {
        if !m.of_the_cpu(flops_per_row) {
            return;
        }
        let gflops = m.fastest_gflops(flops_per_row);
        if self.model_run.as_ref().is_none_or(|r| gflops > r.gflops) {
            self.model_run = Some(ModelRun { backend: m.backend, batch: m.batch, gflops });
        }
    }

    /// The best backend's fastest run so far, or the fastest model run where that was faster:
    /// a model's rate is its mean over its runs, never above its fastest, so no share of the
    /// ceiling exceeds 1. A model can outrun the product where its weights fit the caches
    /// better than the chain's eight matrices, or where its shorter runs miss a noisy host's
    /// stalls that every one of the product's longer runs meets.
    pub fn ceiling(&self) -> Ceiling {
        let per_backend: Vec<(&'static str, f64)> = self
            .trials
            .iter()
            .map(|t| t.measurement())
            .map(|m| (m.backend, m.fastest_gflops(self.flops_per_row)))
            .collect();
        let (best, gflops) = per_backend.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1)).expect("a reference has a backend");
        let mut how = format!(
            "float32 GFLOP/s in the fastest run of {} on y = x·W_1···W_{CEILING_DEPTH}, x [{CEILING_M}, {CEILING_K}], each W [{CEILING_K}, {CEILING_K}], {} thread(s), {CEILING_SECONDS} s each and one run in every turn of the model's",
            per_backend.iter().map(|(b, g)| format!("{b} {g:.1}")).collect::<Vec<_>>().join(", "),
            self.threads,
        );
        match self.model_run.clone().filter(|r| r.gflops > gflops) {
            Some(run) => {
                how.push_str(&format!("; the model's fastest run, {} at batch {}, was faster still", run.backend, run.batch));
                Ceiling { gflops: run.gflops, best: run.backend, per_backend, model_run: Some(run), how }
            }
            None => Ceiling { gflops, best, per_backend, model_run: None, how },
        }
    }
}

/// Runs `info`'s model on `choice` at batch size `batch` for about `seconds` after a warm-up,
/// with inputs of pseudo-random values in [-1, 1).
pub fn measure(info: &ModelInfo, choice: BackendChoice, options: &BackendOptions, batch: usize, seconds: f64) -> Result<Measurement> {
    let mut trial = Trial::open(info, choice, options, batch)?;
    trial.run_for(seconds)?;
    Ok(trial.measurement())
}

/// Turns each backend's time is cut into by [`compare`].
pub const TURNS: usize = 5;

/// The untimed start of each of [`compare`]'s turns, or the whole turn's time where that is
/// shorter.
pub const SETTLE: Duration = Duration::from_millis(50);

/// [`measure`] of every backend in `choices` at one batch size, their `seconds` each cut into
/// [`TURNS`] turns taken in rotation, so that a machine whose speed drifts while it runs (a
/// VM's host does) slows every backend alike and their figures compare. A turn's first
/// [`SETTLE`] (its first run at least) is not timed: it finds the caches filled by the backend
/// before it, and that backend's threads still on the cores (ONNX Runtime's spin for tens of
/// milliseconds after their work, and a backend run on its own meets none). A backend that does not
/// open is returned as its error, in its place. A `reference` given runs once at the start of
/// every turn; its failure is the error.
pub fn compare(
    info: &ModelInfo,
    choices: &[BackendChoice],
    options: &BackendOptions,
    batch: usize,
    seconds: f64,
    reference: Option<&mut Reference>,
) -> Result<Vec<Result<Measurement>>> {
    let trials = choices.iter().map(|&c| Trial::open(info, c, options, batch)).collect();
    compare_trials(info, trials, seconds, reference)
}

/// [`compare`] of trials already open (or their errors).
fn compare_trials(
    info: &ModelInfo,
    mut trials: Vec<Result<Trial>>,
    seconds: f64,
    mut reference: Option<&mut Reference>,
) -> Result<Vec<Result<Measurement>>> {
    for _ in 0..TURNS {
        if let Some(reference) = reference.as_deref_mut() {
            reference.sample()?;
        }
        for slot in trials.iter_mut() {
            if let Ok(trial) = slot {
                let turn = seconds / TURNS as f64;
                if let Err(e) = trial.settle(SETTLE.as_secs_f64().min(turn)).and_then(|_| trial.run_for(turn)) {
                    *slot = Err(e);
                }
            }
        }
    }
    let measured: Vec<Result<Measurement>> = trials.into_iter().map(|t| t.map(|t| t.measurement())).collect();
    if let Some(reference) = reference {
        measured.iter().flatten().for_each(|m| reference.saw(m, info.flops_per_row));
    }
    Ok(measured)
}

/// Which backends [`run`] measures.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Backends {
    /// Every backend; one that cannot run the model, at its first batch size or a later one,
    /// is left out from there ([`Skipped`]).
    All,
    /// These, in this order, each at every batch size: one that cannot is the error, as a
    /// comparison without a backend it was asked for would pass for a whole one.
    Named(Vec<BackendChoice>),
}

impl FromStr for Backends {
    type Err = String;

    /// `all`, or a comma-separated list of [`BackendChoice`]s.
    fn from_str(s: &str) -> std::result::Result<Backends, String> {
        if s == "all" {
            return Ok(Backends::All);
        }
        s.split(',').map(str::parse).collect::<std::result::Result<_, _>>().map(Backends::Named)
    }
}

/// A backend [`run`] left out of `all` from a batch size on (its rows before it are kept), and why.
#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    pub backend: String,
    pub from_batch: usize,
    pub why: String,
}

/// One row of a [`Report`]: a measurement, its GFLOP/s and its [`shares`].
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub measurement: Measurement,
    pub gflops: f64,
    pub share_of_peak: Option<f64>,
    pub share_of_ceiling: Option<f64>,
}

/// What [`run`] measured: rows in the order the backends were asked for, each by batch size.
/// It prints as the command's table.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub model: String,
    pub flops_per_row: u64,
    /// Image states: a row is one generated frame (said where the FLOPs are not counted).
    #[serde(skip)]
    frames: bool,
    pub peak: Peak,
    pub ceiling: Ceiling,
    pub results: Vec<Row>,
    pub skipped: Vec<Skipped>,
}

/// Measures `info`'s model on `backends` at each of `batches` for `seconds` each, in turns
/// ([`compare`]), against this CPU's [`peak`] and the [`Reference`]'s ceiling. Every batch size
/// is checked against the inputs the graph declares, and every backend opened at the first,
/// before the reference's seconds of runs, so that a request that cannot work ends at once.
pub fn run(info: &ModelInfo, backends: &Backends, options: &BackendOptions, batches: &[usize], seconds: f64) -> Result<Report> {
    let Some(&first) = batches.first() else { return Err(Error::Usage("no batch size to measure".into())) };
    for &batch in batches {
        input_shapes(info, batch)?;
    }
    let (mut open, all) = match backends {
        Backends::All => (vec![BackendChoice::Tract, BackendChoice::Dense, BackendChoice::OrtCpu, BackendChoice::OrtCuda], true),
        Backends::Named(choices) => (choices.clone(), false),
    };
    let asked = open.clone();
    let mut skipped = Vec::new();
    let mut trials = Vec::new();
    for choice in asked.iter().copied() {
        match Trial::open(info, choice, options, first) {
            Ok(trial) => trials.push(Ok(trial)),
            Err(e) => {
                leave_out(info, all, &mut skipped, choice, first, e)?;
                open.retain(|c| *c != choice);
            }
        }
    }
    if open.is_empty() {
        let reasons: Vec<String> = skipped.iter().map(|s| format!("{}: {}", s.backend, s.why)).collect();
        return Err(Error::Usage(format!("no backend could run {} ({})", info.path.display(), reasons.join("; "))));
    }
    // The product runs on the CPU engines asked for or, with none (`auto`, `ort-cuda`), on every
    // one that opens, so that a share of it is of the best this CPU's engines do.
    let engines = [BackendChoice::Dense, BackendChoice::OrtCpu, BackendChoice::Tract];
    let cpu: Vec<BackendChoice> = asked.iter().copied().filter(|c| engines.contains(c)).collect();
    let mut reference = Reference::measure(if cpu.is_empty() { &engines } else { &cpu }, options)?;
    let mut placed = Vec::new();
    let mut first_trials = Some(trials);
    for &batch in batches {
        let trials = first_trials.take().unwrap_or_else(|| open.iter().map(|&c| Trial::open(info, c, options, batch)).collect());
        let measured = compare_trials(info, trials, seconds, Some(&mut reference))?;
        for (choice, result) in open.clone().into_iter().zip(measured) {
            match result {
                Ok(m) => placed.push((choice, m)),
                Err(e) => {
                    leave_out(info, all, &mut skipped, choice, batch, e)?;
                    open.retain(|c| *c != choice);
                }
            }
        }
    }
    placed.sort_by_key(|(choice, m)| (asked.iter().position(|c| c == choice), m.batch));
    let (peak, ceiling) = (reference.peak(), reference.ceiling());
    let results = placed
        .into_iter()
        .map(|(_, m)| {
            let (share_of_peak, share_of_ceiling) = shares(&m, info.flops_per_row, &peak, &ceiling);
            Row { gflops: m.gflops(info.flops_per_row), measurement: m, share_of_peak, share_of_ceiling }
        })
        .collect();
    Ok(Report {
        model: info.path.display().to_string(),
        flops_per_row: info.flops_per_row,
        frames: info.spec().is_ok_and(|spec| matches!(spec.state, StateShape::Image { .. })),
        peak,
        ceiling,
        results,
        skipped,
    })
}

/// A backend that cannot run the model at `batch`: left out of `all` with the reason, the error
/// of a backend asked for by name.
fn leave_out(info: &ModelInfo, all: bool, skipped: &mut Vec<Skipped>, choice: BackendChoice, batch: usize, e: Error) -> Result<()> {
    // ONNX Runtime's messages span lines; the backend is named once, by the name it was asked by.
    let why = match e {
        Error::Backend { why, .. } => why,
        other => other.to_string(),
    };
    let why = why.lines().map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join(" ");
    if !all {
        return Err(Error::Usage(format!("{choice} cannot run {} at batch {batch}: {why}", info.path.display())));
    }
    skipped.push(Skipped { backend: choice.to_string(), from_batch: batch, why });
    Ok(())
}

impl fmt::Display for Report {
    /// The command's table: the references, then a line per row, then what was left out.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let peak = &self.peak;
        if peak.gflops > 0.0 {
            writeln!(f, "peak: {:.1} GFLOP/s ({})", peak.gflops, peak.how)?;
        } else {
            writeln!(f, "peak: unknown, the clock being unknown ({})", peak.how)?;
        }
        writeln!(f, "best MatMul: {:.1} GFLOP/s, {} ({})", self.ceiling.gflops, self.ceiling.best, self.ceiling.how)?;
        if self.flops_per_row > 0 {
            writeln!(f, "model: {} ({:.3} MFLOP per row)", self.model, self.flops_per_row as f64 * 1e-6)?;
        } else {
            // Convolutions' work depends on shapes inside the graph, which are not inferred here.
            write!(f, "model: {} (FLOPs not counted: no MatMul, Gemm or convolution of a constant weight, or a convolution of undeclared shape", self.model)?;
            writeln!(f, "{})", if self.frames { "; a row is one generated frame" } else { "" })?;
        }
        write!(f, "{:9} {:>6} {:>12} {:>12} {:>12} {:>9} {:>7} {:>7}", "backend", "batch", "median", "p99", "rows/s", "GFLOP/s", "%peak", "%MatMul")?;
        let percent = |share: Option<f64>| share.map_or(format!("{:>7}", "-"), |s| format!("{:>6.1}%", 100.0 * s));
        for row in &self.results {
            let m = &row.measurement;
            let gflops = if self.flops_per_row > 0 { format!("{:>9.2}", row.gflops) } else { format!("{:>9}", "-") };
            write!(
                f,
                "\n{:9} {:>6} {:>9.1} µs {:>9.1} µs {:>12.0} {gflops} {} {}",
                m.backend,
                m.batch,
                m.median_us,
                m.p99_us,
                m.rows_per_second,
                percent(row.share_of_peak),
                percent(row.share_of_ceiling),
            )?;
        }
        for s in &self.skipped {
            write!(f, "\nskipped {} from batch {}: {}", s.backend, s.from_batch, s.why)?;
        }
        Ok(())
    }
}

/// The shapes of `info`'s inputs in a run of `batch` rows: the batch, then the fixed
/// dimensions the graph declares after it. A graph that declares its batch fixed runs that
/// many rows only, and an engine given more would time a graph the file does not describe.
fn input_shapes(info: &ModelInfo, batch: usize) -> Result<Vec<Vec<usize>>> {
    info.inputs
        .iter()
        .map(|input| {
            let dims = input.shape.as_deref().unwrap_or_default();
            let name = input.name.escape_debug();
            if let Some(Dim::Fixed(n)) = dims.first().filter(|d| **d != Dim::Fixed(batch as i64)) {
                return Err(Error::Usage(format!("input `{name}` declares a fixed batch of {n}: a run of {batch} rows does not fit it")));
            }
            std::iter::once(Ok(batch))
                .chain(dims.iter().skip(1).map(|d| match d {
                    Dim::Fixed(n) => usize::try_from(*n).map_err(|_| Error::Usage(format!("input `{name}` declares a dimension of {n}"))),
                    Dim::Symbol(s) => Err(Error::Usage(format!("input `{name}` has a symbolic dimension `{s}` besides the batch"))),
                }))
                .collect()
        })
        .collect()
}

/// One backend at one batch size: its engine, inputs and the times of its runs so far.
struct Trial {
    engine: Box<dyn backend::Engine>,
    names: Vec<String>,
    shapes: Vec<Vec<usize>>,
    data: Vec<Vec<f32>>,
    outputs: Vec<Output>,
    batch: usize,
    times: Vec<f64>,
}

impl Trial {
    /// Opens the engine, makes the inputs and warms it up.
    fn open(info: &ModelInfo, choice: BackendChoice, options: &BackendOptions, batch: usize) -> Result<Trial> {
        // A counterfactual model computes what `augment` asks of it (a model `augment` refuses:
        // all of its outputs).
        let wanted: Vec<String> = match info.spec() {
            Ok(spec) if options.outputs.is_empty() && info.get("ctdg.kind") == Some("counterfactual") => {
                CounterfactualModel::check(info, &spec).map_or_else(|_| Vec::new(), |names| names.into_iter().map(String::from).collect())
            }
            _ => options.outputs.clone(),
        };
        // Batch 1 is served the way a controller is: a plan built for exactly one row.
        let options = BackendOptions { fixed_batch: (batch == 1).then_some(1), rows: Some(batch), outputs: wanted.clone(), ..options.clone() };
        let shapes = input_shapes(info, batch)?;
        let engine = backend::open(choice, info, &options)?.engine;
        let data = shapes
            .iter()
            .map(|shape| (0..shape.iter().product::<usize>()).map(|i| ((i * 7919 % 2000) as f32 / 1000.0) - 1.0).collect())
            .collect();
        let names = info.inputs.iter().map(|t| t.name.clone()).collect();
        // Else every float output (a D3QN's int64 `action` is its `q_values`' argmax: nothing more to time).
        let outputs = match wanted.as_slice() {
            [] => info.outputs.iter().filter(|t| t.dtype == "float").map(|t| Output::named(&t.name)).collect(),
            wanted => wanted.iter().map(|name| Output::named(name)).collect(),
        };
        let mut trial = Trial { engine, names, shapes, data, outputs, batch, times: Vec::new() };
        // Warm-up: the first runs pay for allocation, and CUDA's for kernel selection.
        for _ in 0..3 {
            trial.run()?;
        }
        Ok(trial)
    }

    /// One timed run, in seconds.
    fn run(&mut self) -> Result<f64> {
        let inputs: Vec<Input> =
            self.names.iter().zip(self.shapes.iter().zip(&self.data)).map(|(name, (shape, data))| Input { name, shape, data }).collect();
        let t = Instant::now();
        self.engine.run(&inputs, &mut self.outputs)?;
        Ok(t.elapsed().as_secs_f64())
    }

    /// Runs untimed for `seconds`, and at least once.
    fn settle(&mut self, seconds: f64) -> Result<()> {
        let started = Instant::now();
        self.run()?;
        while started.elapsed().as_secs_f64() < seconds {
            self.run()?;
        }
        Ok(())
    }

    /// Runs for about `seconds`, and at least three times.
    fn run_for(&mut self, seconds: f64) -> Result<()> {
        let started = Instant::now();
        let budget = Duration::from_secs_f64(seconds);
        let mut runs = 0;
        while started.elapsed() < budget || runs < 3 {
            self.record()?;
            runs += 1;
        }
        Ok(())
    }

    /// One timed run, kept.
    fn record(&mut self) -> Result<()> {
        let took = self.run()?;
        self.times.push(took);
        Ok(())
    }

    fn measurement(&self) -> Measurement {
        let total: f64 = self.times.iter().sum();
        let mut times = self.times.clone();
        times.sort_by(f64::total_cmp);
        let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize] * 1e6;
        Measurement {
            backend: self.engine.name(),
            batch: self.batch,
            runs: times.len(),
            median_us: at(0.5),
            p99_us: at(0.99),
            fastest_us: times[0] * 1e6,
            rows_per_second: (self.batch * times.len()) as f64 / total,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hardware threads of one core count as one core of the peak, and the topology's absence
    /// is told: cpu0 and cpu1 are threads of core 0, cpu2 is core 1, cpu3 of another package.
    #[test]
    fn the_peak_counts_physical_cores_not_hardware_threads() {
        let dir = tempfile::tempdir().unwrap();
        for (cpu, package, core) in [(0, 0, 0), (1, 0, 0), (2, 0, 1), (3, 1, 0)] {
            let topology = dir.path().join(format!("cpu{cpu}/topology"));
            std::fs::create_dir_all(&topology).unwrap();
            std::fs::write(topology.join("physical_package_id"), format!("{package}\n")).unwrap();
            std::fs::write(topology.join("core_id"), format!("{core}\n")).unwrap();
        }
        assert_eq!(physical_cores(dir.path(), &[0, 1]), Some(1));
        assert_eq!(physical_cores(dir.path(), &[0, 1, 2]), Some(2));
        assert_eq!(physical_cores(dir.path(), &[0, 1, 2, 3]), Some(3));
        assert_eq!(physical_cores(dir.path(), &[0, 4]), None);
        assert!((1..=crate::backend::cores()).contains(&cores_for(64)));
        assert_eq!(cores_for(1), 1);
    }

    /// Shares are of this CPU's references: none for a GPU's rows, none of the peak where the
    /// clock is unknown, none for a model whose FLOPs are not counted.
    #[test]
    fn shares_are_of_the_cpu_and_only_where_known() {
        let row = |backend| Measurement { backend, batch: 4, runs: 3, median_us: 4.0, p99_us: 4.0, fastest_us: 4.0, rows_per_second: 1e6 };
        let peak = |gflops| Peak { gflops, cores: 2, ghz: 1.0, fma_units: 1, lanes: 8, isa: "avx2+fma", how: String::new() };
        let ceiling = Ceiling { gflops: 400.0, best: "dense", per_backend: vec![("dense", 400.0)], model_run: None, how: String::new() };
        let near = |got: Option<f64>, want: f64| got.is_some_and(|g| (g - want).abs() < 1e-12);
        // 1e6 rows/s of 1e5 FLOPs: 100 GFLOP/s.
        let (of_peak, of_ceiling) = shares(&row("dense"), 100_000, &peak(200.0), &ceiling);
        assert!(near(of_peak, 0.5) && near(of_ceiling, 0.25), "{of_peak:?} {of_ceiling:?}");
        let (of_peak, of_ceiling) = shares(&row("dense"), 100_000, &peak(0.0), &ceiling);
        assert!(of_peak.is_none() && near(of_ceiling, 0.25));
        assert_eq!(shares(&row("ort-cuda"), 100_000, &peak(200.0), &ceiling), (None, None));
        assert_eq!(shares(&row("dense"), 0, &peak(200.0), &ceiling), (None, None));
    }

    /// The peak is never below a model's fastest run: where the probe only saw a slower moment,
    /// the clock rises to what the run needs, and says so; a further round of the probe can
    /// only raise the rate it keeps.
    #[test]
    fn the_peak_is_never_below_a_model_run_or_a_round_of_the_probe() {
        // Two units at 2 GHz: 2 cores x 2 GHz x 2 x 8 lanes x 2 = 128 GFLOP/s.
        let probe = PeakProbe { cores: 2, isa: "avx2+fma", lanes: 8, mhz: 2000.0, clock_from: "a test", rate: Some(4e9), turn_iters: 1 };
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9 * b;
        let peak = probe.peak(None);
        assert!(near(peak.gflops, 128.0) && peak.fma_units == 2, "{peak:?}");
        let run = |gflops| ModelRun { backend: "dense", batch: 4096, gflops };
        let below = probe.peak(Some(&run(100.0)));
        assert!(near(below.gflops, 128.0) && !below.how.contains("raised"), "{below:?}");
        let above = probe.peak(Some(&run(160.0)));
        assert!(near(above.gflops, 160.0) && near(above.ghz, 2.5), "{above:?}");
        assert!(above.how.contains("2.50 GHz") && above.how.contains("raised to what the model's fastest run (dense, batch 4096) needs"), "{}", above.how);
        // With neither a clock nor a probe, the peak stays unknown, whatever a model ran at.
        let unknown = PeakProbe { mhz: 0.0, rate: None, ..probe.clone() }.peak(Some(&run(160.0)));
        assert_eq!(unknown.gflops, 0.0, "{unknown:?}");
        let mut probe = PeakProbe::new(1);
        let first = probe.rate;
        probe.sample();
        assert!(probe.rate >= first, "{:?} after {first:?}", probe.rate);
    }

    /// The ceiling's product runs once at the start of every turn of a comparison, and the
    /// ceiling is the fastest of all its runs, or of the model's where one was faster.
    #[test]
    fn the_reference_runs_in_every_turn_and_keeps_its_fastest_run() {
        let options = BackendOptions { threads: Some(1), ..Default::default() };
        let mut reference = Reference::measure(&[BackendChoice::Dense], &options).unwrap();
        let before = reference.trials[0].times.len();
        let info = ModelInfo::read("models/acrobot/s-ctdg.onnx".as_ref()).unwrap();
        let measured = compare(&info, &[BackendChoice::Dense], &options, 64, 0.05, Some(&mut reference)).unwrap();
        assert_eq!(measured[0].as_ref().unwrap().backend, "dense");
        let times = &reference.trials[0].times;
        assert_eq!(times.len(), before + TURNS);
        let fastest = times.iter().copied().fold(f64::INFINITY, f64::min);
        let ceiling = reference.ceiling();
        let expected = 2.0 * (CEILING_DEPTH * CEILING_M * CEILING_K * CEILING_K) as f64 / fastest * 1e-9;
        assert_eq!(ceiling.per_backend.len(), 1);
        assert!((ceiling.per_backend[0].1 - expected).abs() < 1e-9 * expected, "{:?} against {expected}", ceiling.per_backend);
        assert_eq!(ceiling.best, "dense");
        // The model's fastest run is kept, and is the ceiling where it beat the product's (as
        // a small batch on one thread can, its weights staying in the caches).
        let m = measured[0].as_ref().unwrap();
        let model = m.fastest_gflops(info.flops_per_row);
        assert!(model >= m.gflops(info.flops_per_row));
        assert_eq!(reference.model_run.as_ref().map(|r| (r.backend, r.batch, r.gflops)), Some(("dense", 64, model)));
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9 * b;
        assert!(near(ceiling.gflops, expected.max(model)), "{} against {expected} and {model}", ceiling.gflops);
        assert_eq!(ceiling.model_run.is_some(), ceiling.gflops == model);
        for (model, above) in [(0.5 * expected, false), (2.0 * expected, true)] {
            reference.model_run.as_mut().unwrap().gflops = model;
            let ceiling = reference.ceiling();
            assert!(near(ceiling.gflops, expected.max(model)));
            assert_eq!(ceiling.model_run.is_some(), above);
            assert_eq!(ceiling.how.contains("the model's fastest run, dense at batch 64, was faster still"), above, "{}", ceiling.how);
        }
    }
}
