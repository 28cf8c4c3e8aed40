//! Counterfactual augmentation: where a [`Dataset`] meets a [`CounterfactualModel`].
//!
//! This is Algorithm 2 of the thesis (and Algorithm 1, which has the same interface): for each
//! observed transition T = (s_t, a_t, r_{t+1}, s_{t+1}), draw `factor - 1` counterfactual
//! actions a' != a_t and let the model abduct the noise from T and predict (s'_{t+1}, r'_{t+1})
//! under a'. The file is streamed: records are copied through as they are read, transitions
//! are gathered into batches for the model, and the generated transitions are written on
//! `/ctdg/counterfactuals` after each batch. The output appears only once it is complete.
//!
//! Randomness is keyed by `(seed, transition index, draw)`, so the output does not depend on
//! the batch size or on how the work is split.
//!
//! ```no_run
//! use ctdg_infer::{augment::{augment, AugmentOptions}, backend, dataset::Dataset, model};
//!
//! let dataset = Dataset::open("data.mcap".as_ref())?;
//! let info = model::ModelInfo::read("s-ctdg.onnx".as_ref())?;
//! let spec = info.spec()?;
//! let engine = backend::open(backend::BackendChoice::Tract, &info, &Default::default())?.engine;
//! let mut model = model::CounterfactualModel::new(info, spec, engine)?;
//! let options = AugmentOptions::new("data.augmented.mcap".into());
//! let report = augment(&dataset, &mut model, &options)?;
//! assert_eq!(report.counterfactuals, report.observed * 3); // factor 4
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{collections::BTreeMap, path::PathBuf, time::Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use mcap::records::MessageHeader;

use crate::{
    contract::{ActionSpace, Spec, AUGMENTATION_RECORD, COUNTERFACTUALS_TOPIC, FORMAT_VERSION},
    dataset::{decode_transition, encode_into, Dataset, Output, Record},
    error::{Error, Result},
    model::{Batch, CounterfactualModel},
    proto,
};

/// How to augment.
#[derive(Debug, Clone)]
pub struct AugmentOptions {
    pub output: PathBuf,
    /// The dataset grows by this factor: `factor - 1` counterfactuals per observed transition.
    pub factor: u32,
    pub seed: u64,
    /// Model rows per batch (a transition's counterfactuals stay in one batch).
    pub batch: usize,
    /// Draw a progress bar on standard error.
    pub progress: bool,
}

impl AugmentOptions {
    /// The defaults of the command line: factor 4, seed 0, batches of 4096 rows.
    pub fn new(output: PathBuf) -> AugmentOptions {
        AugmentOptions { output, factor: 4, seed: 0, batch: 4096, progress: false }
    }
}

/// What [`augment`] did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AugmentReport {
    pub output: PathBuf,
    pub observed: u64,
    pub counterfactuals: u64,
    /// Every record copied through, observed transitions included.
    pub records_copied: u64,
    pub seconds: f64,
    pub backend: &'static str,
}

/// The counter-based generator behind every draw: SplitMix64 (Steele et al., 2014) over a
/// key mixed from the seed and the transition index, so each transition's draws are fixed.
struct Draws(u64);

impl Draws {
    fn new(seed: u64, index: u64) -> Draws {
        Draws(mix(seed ^ mix(index.wrapping_add(0x9E37_79B9_7F4A_7C15))))
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.0)
    }

    /// Uniform in [0, 1), 24 bits: every value is an exact f32.
    fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in 0..n without modulo bias (Lemire's multiply-shift).
    fn below(&mut self, n: u32) -> u32 {
        ((self.next_u64() >> 32) * n as u64 >> 32) as u32
    }
}

fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A counterfactual action, as it is recorded.
#[derive(Debug, Clone, PartialEq)]
enum CfAction {
    Discrete(u32),
    Box(Vec<f32>),
}

/// Draws `count` counterfactual actions for observed transition `index` whose action was
/// `observed` (discrete): uniformly among the *other* actions; (box): uniformly in the box.
fn draw_actions(space: ActionSpace, seed: u64, index: u64, observed: u32, count: u32, out: &mut Vec<CfAction>) {
    let mut draws = Draws::new(seed, index);
    for _ in 0..count {
        out.push(match space {
            ActionSpace::Discrete(n) => {
                let k = draws.below(n - 1);
                CfAction::Discrete(if k >= observed { k + 1 } else { k })
            }
            ActionSpace::Box { dim, low, high } => {
                CfAction::Box((0..dim).map(|_| low + (high - low) * draws.unit()).collect())
            }
        });
    }
}

/// An observed transition waiting for its batch to run.
struct Pending {
    header: MessageHeader,
    transition: proto::Transition,
}

/// Checks one observed transition against the dataset's spec; returns its model action.
fn check_transition(t: &proto::Transition, spec: &Spec, action: &mut Vec<f32>) -> Result<()> {
    let d = spec.state_dim.unwrap_or(0);
    let bad = |why: String| Error::Data(format!("observed transition {}: {why}", t.index));
    if t.state.len() != spec.stack_len * d {
        return Err(bad(format!(
            "`state` has {} floats, the dataset declares stack_len {} x state_dim {d} = {}",
            t.state.len(),
            spec.stack_len,
            spec.stack_len * d
        )));
    }
    if t.next_frame.len() != d {
        return Err(bad(format!("`next_frame` has {} floats, state_dim is {d}", t.next_frame.len())));
    }
    if let Some(v) = t.state.iter().chain(&t.next_frame).find(|v| !v.is_finite()) {
        return Err(bad(format!("its state holds the non-finite value {v}")));
    }
    action.clear();
    match spec.action_space {
        ActionSpace::Discrete(n) => {
            if t.discrete_action >= n {
                return Err(bad(format!("`discrete_action` {} is outside discrete:{n}", t.discrete_action)));
            }
            action.resize(n as usize, 0.0);
            action[t.discrete_action as usize] = 1.0;
        }
        ActionSpace::Box { dim, .. } => {
            if t.action.len() != dim || t.action.iter().any(|v| !v.is_finite()) {
                return Err(bad(format!("`action` is {:?}, the box has {dim} finite values", t.action)));
            }
            action.extend_from_slice(&t.action);
        }
    }
    Ok(())
}

fn one_hot(action: &CfAction, width: usize, out: &mut Vec<f32>) {
    out.clear();
    match action {
        CfAction::Discrete(k) => {
            out.resize(width, 0.0);
            out[*k as usize] = 1.0;
        }
        CfAction::Box(values) => out.extend_from_slice(values),
    }
}

/// The batch being gathered and everything needed to write its results.
struct Augmenter<'m> {
    model: &'m mut CounterfactualModel,
    spec: Spec,
    factor: u32,
    seed: u64,
    channel: u16,
    generator: String,
    batch: Batch,
    pending: Vec<Pending>,
    actions: Vec<CfAction>,
    scratch_action: Vec<f32>,
    scratch_cf_action: Vec<f32>,
    message: proto::Transition,
    buffer: Vec<u8>,
    written: u64,
    non_finite: u64,
    first_non_finite: Option<u64>,
}

impl Augmenter<'_> {
    fn push(&mut self, header: MessageHeader, transition: proto::Transition) -> Result<()> {
        check_transition(&transition, &self.spec, &mut self.scratch_action)?;
        let first = self.actions.len();
        let observed = transition.discrete_action;
        draw_actions(self.spec.action_space, self.seed, transition.index, observed, self.factor - 1, &mut self.actions);
        let width = self.spec.action_width();
        for j in first..self.actions.len() {
            one_hot(&self.actions[j], width, &mut self.scratch_cf_action);
            self.batch.push(&transition.state, &transition.next_frame, &self.scratch_action, &self.scratch_cf_action);
        }
        self.pending.push(Pending { header, transition });
        Ok(())
    }

    /// Runs the gathered batch and writes its counterfactuals, in source order.
    fn flush(&mut self, output: &mut Output) -> Result<()> {
        if self.batch.rows() == 0 {
            self.pending.clear();
            return Ok(());
        }
        let prediction = self.model.predict(&self.batch)?;
        let d = self.spec.state_dim.unwrap_or(0);
        let per = (self.factor - 1) as usize;
        for (i, pending) in self.pending.iter().enumerate() {
            for j in 0..per {
                let row = i * per + j;
                let next = &prediction.cf_next_state[row * d..(row + 1) * d];
                let reward = prediction.cf_reward[row];
                let terminated = prediction.cf_terminated.map(|t| t[row]);
                let bad = next.iter().chain([&reward]).chain(terminated.as_ref()).filter(|v| !v.is_finite()).count();
                if bad > 0 {
                    self.non_finite += bad as u64;
                    self.first_non_finite.get_or_insert(pending.transition.index);
                }
                if self.non_finite > 0 {
                    // Nothing of this run will be kept; keep counting for the report.
                    continue;
                }
                let source = &pending.transition;
                let m = &mut self.message;
                m.index = self.written;
                m.episode = source.episode;
                m.step = source.step;
                m.state.clear();
                m.state.extend_from_slice(&source.state);
                m.next_frame.clear();
                m.next_frame.extend_from_slice(next);
                m.action.clear();
                match &self.actions[row] {
                    CfAction::Discrete(k) => m.discrete_action = *k,
                    CfAction::Box(values) => m.action.extend_from_slice(values),
                }
                m.reward = reward;
                m.terminated = terminated.map_or(source.terminated, |p| p > 0.5);
                m.truncated = source.truncated;
                m.source_index = source.index;
                encode_into(&*m, &mut self.buffer);
                let header = MessageHeader {
                    channel_id: self.channel,
                    sequence: self.written as u32,
                    log_time: pending.header.log_time,
                    publish_time: pending.header.publish_time,
                };
                output.write_message(&header, &self.buffer)?;
                self.written += 1;
            }
        }
        self.batch.clear();
        self.pending.clear();
        self.actions.clear();
        Ok(())
    }
}

/// Augments `dataset` with `model` into `options.output` (see the module documentation).
/// Checks everything it can before writing; on any failure the output does not appear.
pub fn augment(dataset: &Dataset, model: &mut CounterfactualModel, options: &AugmentOptions) -> Result<AugmentReport> {
    let started = Instant::now();
    if options.factor < 1 {
        return Err(Error::Usage(format!("--factor {} is below 1; 1 copies the dataset, 4 quadruples it", options.factor)));
    }
    if options.batch == 0 {
        return Err(Error::Usage("--batch 0: a batch needs at least one row".into()));
    }
    dataset.spec.check_model(&model.spec)?;
    if let ActionSpace::Discrete(1) = dataset.spec.action_space {
        if options.factor > 1 {
            return Err(Error::Usage("the action space is discrete:1: there is no other action to take".into()));
        }
    }
    if dataset.counterfactuals_channel.is_some() {
        return Err(Error::Usage(format!(
            "{} already has a `{COUNTERFACTUALS_TOPIC}` channel; augment the original dataset instead",
            dataset.path.display()
        )));
    }
    let model_id = model.info.get("ctdg.model_id").unwrap_or("").to_string();
    let framework = model.info.get("ctdg.framework").unwrap_or("").to_string();
    let backend = model.engine().name();

    let mut output = Output::create(&options.output, &dataset.path, &dataset.profile)?;
    let ids = dataset.free_ids();
    output.add_transition_channel(COUNTERFACTUALS_TOPIC, ids)?;
    let channel = ids.1;
    let mut augmenter = Augmenter {
        spec: model.spec.clone(),
        model,
        factor: options.factor,
        seed: options.seed,
        channel,
        generator: model_id.clone(),
        batch: Batch::new(&dataset.spec),
        pending: Vec::new(),
        actions: Vec::new(),
        scratch_action: Vec::new(),
        scratch_cf_action: Vec::new(),
        message: proto::Transition::default(),
        buffer: Vec::new(),
        written: 0,
        non_finite: 0,
        first_non_finite: None,
    };
    augmenter.message.origin = proto::Origin::Counterfactual as i32;
    augmenter.message.generator = augmenter.generator.clone();

    let progress = if options.progress {
        let bar = ProgressBar::with_draw_target(Some(dataset.transitions), ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template("{spinner} augmenting [{bar:40}] {pos}/{len} transitions, {per_sec}, eta {eta}")
                .expect("a valid template")
                .progress_chars("=> "),
        );
        bar
    } else {
        ProgressBar::hidden()
    };

    let (mut observed, mut copied) = (0u64, 0u64);
    for record in dataset.records()? {
        let record = record?;
        output.copy(&record)?;
        copied += 1;
        if let Record::Message { channel_id, header, data } = record {
            if channel_id == dataset.transitions_channel {
                augmenter.push(header, decode_transition(&data)?)?;
                observed += 1;
                progress.inc(1);
                if augmenter.batch.rows() >= options.batch {
                    augmenter.flush(&mut output)?;
                }
            }
        }
    }
    augmenter.flush(&mut output)?;
    progress.finish_and_clear();
    if let Some(first_index) = augmenter.first_non_finite {
        return Err(Error::NonFinite { count: augmenter.non_finite, first_index });
    }
    let counterfactuals = augmenter.written;
    let record: BTreeMap<String, String> = [
        ("format_version", FORMAT_VERSION.to_string()),
        ("model_id", model_id),
        ("framework", framework),
        ("factor", options.factor.to_string()),
        ("seed", options.seed.to_string()),
        ("backend", backend.to_string()),
        ("observed", observed.to_string()),
        ("counterfactuals", counterfactuals.to_string()),
        ("tool", concat!("ctdg-infer ", env!("CARGO_PKG_VERSION")).to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    output.write_metadata(AUGMENTATION_RECORD, record)?;
    output.commit()?;
    Ok(AugmentReport {
        output: options.output.clone(),
        observed,
        counterfactuals,
        records_copied: copied,
        seconds: started.elapsed().as_secs_f64(),
        backend,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discrete_draws_are_other_actions_and_cover_them() {
        let mut seen = [0u32; 5];
        for index in 0..2000 {
            let observed = (index % 5) as u32;
            let mut out = Vec::new();
            draw_actions(ActionSpace::Discrete(5), 7, index, observed, 3, &mut out);
            for a in out {
                let CfAction::Discrete(k) = a else { panic!("box action for a discrete space") };
                assert_ne!(k, observed);
                seen[k as usize] += 1;
            }
        }
        // 6000 draws over 5 actions: each near 1200.
        assert!(seen.iter().all(|&n| (1000..1400).contains(&n)), "{seen:?}");
    }

    #[test]
    fn box_draws_stay_in_the_box_and_depend_only_on_the_key() {
        let space = ActionSpace::Box { dim: 6, low: -1.0, high: 1.0 };
        let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
        draw_actions(space, 3, 42, 0, 4, &mut a);
        draw_actions(space, 3, 42, 0, 4, &mut b);
        draw_actions(space, 3, 43, 0, 4, &mut c);
        assert_eq!(a, b);
        assert_ne!(a, c);
        for action in a {
            let CfAction::Box(v) = action else { panic!("discrete action for a box") };
            assert_eq!(v.len(), 6);
            assert!(v.iter().all(|x| (-1.0..1.0).contains(x)));
        }
    }
}
