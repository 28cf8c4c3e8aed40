//! Counterfactual augmentation: where a [`Dataset`] meets a [`CounterfactualModel`].
//!
//! This is Algorithm 2 of the thesis (and Algorithm 1, which has the same interface): for each
//! observed transition T = (s_t, a_t, r_{t+1}, s_{t+1}), draw `factor - 1` counterfactual
//! actions a' != a_t and let the model abduct the noise from T and predict (s'_{t+1}, r'_{t+1})
//! under a'. The file is streamed: records are copied through as they are read, transitions
//! are gathered into batches for the model, and the generated transitions are written on
//! `/ctdg/counterfactuals` after each batch. The output appears only once it is complete.
//! For image states the PNG work stays in the I/O stages and uses every core: the reader
//! decodes the frames it reads ahead in parallel, the writer encodes a batch's generated frames
//! in parallel, and both keep file order, so the output does not depend on the thread count.
//!
//! Randomness is keyed by `(seed, transition index, draw)`, so the output does not depend on
//! the batch size or on how the work is split.
//!
//! The model computes each distinct row once. Counterfactuals of one transition that drew the
//! same discrete action have the same inputs, and a graph that draws nothing at random
//! ([`ModelInfo::random_node`](crate::onnx::ModelInfo::random_node)) gives them the same
//! outcome, so they share one row of the batch: with 3 actions and factor 4, the 3
//! counterfactuals of a transition take 1.75 rows on average, and with 2 actions one row. The
//! output is the same as with a row each.
//!
//! [`Job::open`] builds the pair from paths and flags as the command line and the Python module
//! do: the dataset checked, the model's interface checked against it, the engine chosen for the
//! job's batches. Or build them yourself:
//!
//! ```no_run
//! use ctdg_infer::{augment::{augment, AugmentOptions}, backend, dataset::Dataset, model, onnx};
//!
//! let dataset = Dataset::open("data.mcap".as_ref())?;
//! let info = onnx::ModelInfo::read("s-ctdg.onnx".as_ref())?;
//! let spec = info.spec()?;
//! let engine = backend::open(backend::BackendChoice::Tract, &info, &Default::default())?.engine;
//! let mut model = model::CounterfactualModel::new(info, spec, engine)?;
//! let options = AugmentOptions::new("data.augmented.mcap".into());
//! let report = augment(&dataset, &mut model, &options)?;
//! assert_eq!(report.counterfactuals, report.observed * 3); // factor 4
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{
    cell::Cell,
    collections::{BTreeMap, VecDeque},
    path::{Path, PathBuf},
    sync::mpsc::{sync_channel, Receiver, SyncSender},
    time::Instant,
};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use mcap::records::MessageHeader;

use prost::Message as _;

use crate::{
    contract::{ActionSpace, Seen, Spec, StateShape, AUGMENTATION_RECORD, COUNTERFACTUALS_TOPIC, FORMAT_VERSION},
    dataset::{decode_transition_into, encode_into, Dataset, OutputFile, Record, Records},
    error::{Error, Result},
    backend::{self, BackendChoice, BackendOptions},
    frames::{self, CompressedImage, Frame, FrameCache, FrameShape, COUNTERFACTUAL_FRAMES_TOPIC, FRAME_DESCRIPTORS, FRAME_SCHEMA},
    model::{Batch, CounterfactualModel},
    onnx::ModelInfo,
    proto,
    rng::Rng,
    stop::Stop,
};

/// A dataset and the model to augment it with, opened from their paths, checked against each
/// other, the engine chosen for the job's batches.
pub struct Job {
    pub dataset: Dataset,
    pub model: CounterfactualModel,
    /// Which engine runs the graph and why (the command line's `backend: ...` line).
    pub reason: String,
}

impl Job {
    /// Opens `data` and `model`, refuses a model that disagrees with the dataset before an
    /// engine is built, and opens `choice` with `backend` for the runs `options` will make.
    /// The dataset's check, a whole pass over the file, overlaps the model's reading; a bad
    /// model is still the error reported first.
    pub fn open(model: &Path, data: &Path, choice: BackendChoice, backend: &BackendOptions, options: &AugmentOptions) -> Result<Job> {
        let (info, dataset) = std::thread::scope(|s| {
            let dataset = s.spawn(|| Dataset::open(data));
            (ModelInfo::read(model), dataset.join().expect("the dataset's check panicked"))
        });
        let info = info?;
        let spec = info.spec()?;
        let dataset = dataset?;
        dataset.spec.check_model(&spec)?;
        // The reader and writer share the cores between runs.
        let rows = options.rows(&dataset, shares_rows(spec.action_space, &info));
        let backend = BackendOptions { rows: Some(rows), yield_between_runs: true, ..backend.clone() };
        let (model, reason) = CounterfactualModel::open(info, spec, choice, &backend)?;
        Ok(Job { dataset, model, reason })
    }
}

/// How to augment.
#[derive(Debug, Clone)]
pub struct AugmentOptions {
    pub output: PathBuf,
    /// The dataset grows by this factor: `factor - 1` counterfactuals per observed transition.
    pub factor: u32,
    pub seed: u64,
    /// Model rows per batch, at most [`MAX_BATCH`]; a transition's counterfactuals may span
    /// batches, so memory does not grow with the factor.
    pub batch: usize,
    /// Draw a progress bar on standard error.
    pub progress: bool,
    /// Image states: the decoded frames kept to assemble stacks ([`FrameCache`]); by default
    /// (`None`) as many as the dataset's transitions reach back ([`FrameReach`](crate::dataset::FrameReach)), and fewer is
    /// refused before anything is written.
    pub frame_cache: Option<usize>,
    /// Checked before each batch: once requested, the run ends with nothing written.
    pub stop: Stop,
}

impl AugmentOptions {
    /// The defaults of the command line: factor 4, seed 0, batches of 4096 rows, a frame cache
    /// of the dataset's reach.
    pub fn new(output: PathBuf) -> AugmentOptions {
        AugmentOptions {
            output,
            factor: 4,
            seed: 0,
            batch: DEFAULT_BATCH,
            progress: false,
            frame_cache: None,
            stop: Stop::default(),
        }
    }

    /// The rows of this job's largest model run on `dataset`: a batch ([`AugmentOptions::rows_per_batch`]),
    /// or every row of the job where they are fewer ([`BackendOptions::rows`](crate::backend::BackendOptions::rows)):
    /// a row per counterfactual, or, where counterfactuals that drew the same action share one
    /// (`shared`, [`shares_rows`]), the expected count of distinct actions among a transition's
    /// `factor - 1` draws from the n - 1 others, (n - 1)(1 - (1 - 1/(n - 1))^(factor - 1)).
    pub fn rows(&self, dataset: &Dataset, shared: bool) -> usize {
        let draws = f64::from(self.factor.saturating_sub(1));
        let per_transition = match dataset.spec.action_space {
            ActionSpace::Discrete(n) if shared && n > 1 => {
                let others = f64::from(n - 1);
                others * (1.0 - (1.0 - 1.0 / others).powf(draws))
            }
            _ => draws,
        };
        // A float past usize::MAX converts to usize::MAX.
        let rows = (dataset.transitions as f64 * per_transition).ceil() as usize;
        self.rows_per_batch(&dataset.spec).min(rows)
    }

    /// The counterfactuals this job generates on `dataset`: `factor - 1` per observed transition.
    pub fn counterfactuals(&self, dataset: &Dataset) -> u64 {
        dataset.transitions.saturating_mul(u64::from(self.factor.saturating_sub(1)))
    }

    /// The rows of a whole batch for experience of `spec`: `batch`, fewer where their model
    /// inputs and outputs would take more than `BATCH_BYTES` (image states).
    pub fn rows_per_batch(&self, spec: &Spec) -> usize {
        let row_bytes = spec.row_floats().map_or(usize::MAX, |floats| floats.saturating_mul(4));
        self.batch.min((BATCH_BYTES / row_bytes).max(1))
    }
}

/// Generated frames take the ids from 2^63 up (2^63 + the counterfactual's index), above a
/// dataset's own, or from just above its largest where that is 2^63 or more.
pub const GENERATED_FRAME_IDS: u64 = 1 << 63;

/// The first id of `counterfactuals` generated frames, above every frame id of `dataset`
/// ([`GENERATED_FRAME_IDS`] where its ids stay below); refused where u64 has no room left.
fn generated_frame_ids(dataset: &Dataset, counterfactuals: u64) -> Result<u64> {
    let base = match dataset.frame_reach.as_ref().and_then(|r| r.max_id) {
        Some(max) if max >= GENERATED_FRAME_IDS => max.checked_add(1),
        _ => Some(GENERATED_FRAME_IDS),
    };
    base.filter(|base| base.checked_add(counterfactuals).is_some()).ok_or_else(|| {
        Error::Data(format!(
            "the dataset's frame ids leave no room for the ids of {counterfactuals} generated frames above them \
             (a frame id is a uint64); renumber its frames from 0"
        ))
    })
}
/// The most bytes of model inputs and outputs one batch may hold: an image batch has fewer
/// rows than `--batch` where its frames would take more.
const BATCH_BYTES: usize = 64 << 20;

/// What [`augment`] did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AugmentReport {
    pub output: PathBuf,
    pub observed: u64,
    pub counterfactuals: u64,
    /// Every record copied through, observed transitions included.
    pub records_copied: u64,
    /// Rows the model computed: at most one per counterfactual, fewer where they share rows
    /// (see the module documentation).
    pub model_rows: u64,
    pub seconds: f64,
    pub backend: &'static str,
}

/// Model rows per batch by default.
pub const DEFAULT_BATCH: usize = 4096;

/// The largest `--batch`: the engines' working memory grows with the rows of a batch.
pub const MAX_BATCH: usize = 65_536;

/// The largest `--frame-cache`: the frames it holds are memory.
pub const MAX_FRAME_CACHE: usize = 1 << 20;

/// Draws `count` counterfactual actions from `draws`, the stream of an observed transition
/// whose action was `observed` (discrete): uniformly among the *other* actions; (box):
/// uniformly in the box. Appends each as the model sees it to `model_input` (one-hot, or the
/// box values) and, for discrete spaces, its index to `indices`.
fn draw_actions(
    space: ActionSpace,
    draws: &mut Rng,
    observed: u32,
    count: usize,
    model_input: &mut Vec<f32>,
    indices: &mut Vec<u32>,
) {
    for _ in 0..count {
        match space {
            ActionSpace::Discrete(n) => {
                let k = draws.below(n - 1);
                let k = if k >= observed { k + 1 } else { k };
                indices.push(k);
                push_one_hot(n, k, model_input);
            }
            ActionSpace::Box { dim, low, high } => {
                // In f64: `high - low` overflows f32 for bounds past ±1.7e38, and the draw, rounded
                // once, stays within [low, high].
                let (low, high) = (f64::from(low), f64::from(high));
                model_input.extend((0..dim).map(|_| (low + (high - low) * f64::from(draws.uniform_f32())) as f32));
            }
        }
    }
}

/// Appends action `k` of `n` as the model sees it: a one-hot vector (§2).
fn push_one_hot(n: u32, k: u32, out: &mut Vec<f32>) {
    let at = out.len();
    out.resize(at + n as usize, 0.0);
    out[at + k as usize] = 1.0;
}

/// Checks one observed transition against the dataset's spec ([`Spec::check_transition`]) and
/// appends its action as the model sees it (one-hot, or the box values) to `action`.
fn check_transition(t: &proto::Transition, spec: &Spec, seen: &mut Seen, action: &mut Vec<f32>) -> Result<()> {
    spec.check_transition(t, seen)?;
    match spec.action_space {
        ActionSpace::Discrete(n) => push_one_hot(n, t.discrete_action, action),
        ActionSpace::Box { .. } => action.extend_from_slice(&t.action),
    }
    Ok(())
}

/// The header of a message not yet read.
const NO_HEADER: MessageHeader = MessageHeader { channel_id: 0, sequence: 0, log_time: 0, publish_time: 0 };

/// What the writer needs of an observed transition of a slot to write its counterfactuals, and
/// which of the slot's rows hold them: all of them, or the part that fitted (the rest are in
/// the next slots). Its buffers are kept from slot to slot, so copying allocates nothing.
struct Observed {
    header: MessageHeader,
    index: u64,
    episode: u64,
    step: u32,
    terminated: bool,
    truncated: bool,
    /// s_t: the state's values, or for image states the ids of its stacked frames.
    state: Vec<f32>,
    state_frames: Vec<u64>,
    /// Its counterfactuals in this slot: `first..first + count` of the slot's `cf_rows`.
    first: usize,
    count: usize,
}

impl Observed {
    fn empty() -> Observed {
        Observed {
            header: NO_HEADER,
            index: 0,
            episode: 0,
            step: 0,
            terminated: false,
            truncated: false,
            state: Vec::new(),
            state_frames: Vec::new(),
            first: 0,
            count: 0,
        }
    }

    fn copy(&mut self, header: &MessageHeader, t: &proto::Transition) {
        self.header = *header;
        (self.index, self.episode, self.step, self.terminated, self.truncated) = (t.index, t.episode, t.step, t.terminated, t.truncated);
        self.state.clone_from(&t.state);
        self.state_frames.clone_from(&t.state_frames);
    }
}

/// One batch in flight through the pipeline: the records read since the previous slot, in
/// file order, and the model rows and results of the observed transitions among them. Slots
/// circulate (reader, then model, then writer, then back), so their buffers are reused.
struct Slot {
    records: Vec<Record>,
    observed: Vec<Observed>,
    /// How many of `observed` are in use (the rest are kept for their buffers).
    used: usize,
    /// Model inputs, filled row by row.
    batch: Batch,
    /// Per counterfactual, in order: its row of `batch`, and its discrete action (empty for
    /// box spaces).
    cf_rows: Vec<u32>,
    cf_indices: Vec<u32>,
    cf_next_state: Vec<f32>,
    cf_reward: Vec<f32>,
    cf_terminated: Option<Vec<f32>>,
    /// Message buffers the writer is done with, for the reader to reuse.
    spare: Vec<Vec<u8>>,
}

impl Slot {
    fn new(batch: Batch) -> Slot {
        Slot {
            records: Vec::new(),
            observed: Vec::new(),
            used: 0,
            batch,
            cf_rows: Vec::new(),
            cf_indices: Vec::new(),
            cf_next_state: Vec::new(),
            cf_reward: Vec::new(),
            cf_terminated: None,
            spare: Vec::new(),
        }
    }

    fn clear(&mut self) {
        for record in self.records.drain(..) {
            if let Record::Message { data, .. } = record {
                self.spare.push(data);
            }
        }
        self.used = 0;
        self.batch.clear();
        self.cf_rows.clear();
        self.cf_indices.clear();
    }

    /// Whether the model's rows reach `target`, or the counterfactuals sharing them reach
    /// [`SHARED_PER_ROW`] times that.
    fn full(&self, target: usize) -> bool {
        self.batch.rows() >= target || self.cf_rows.len() >= SHARED_PER_ROW * target
    }

    /// The index of the observed transition one of whose counterfactuals was computed on `row`.
    fn source_of(&self, row: usize) -> Option<u64> {
        let row = row as u32;
        self.observed[..self.used].iter().find(|o| self.cf_rows[o.first..o.first + o.count].contains(&row)).map(|o| o.index)
    }
}

/// A slot is handed on once it holds this many records, even with few model rows (factor 1).
const MAX_RECORDS_PER_SLOT: usize = 4096;
/// A slot is handed on once it holds this many counterfactuals per row of its target, even
/// with few model rows (a factor far above the number of actions): what the writer does and
/// keeps grows with the counterfactuals.
const SHARED_PER_ROW: usize = 8;
/// Discrete spaces of up to this many actions share rows, through a table of a row per action;
/// in larger ones a repeated draw is rare at any factor that fits a disk.
const MAX_SHARED_ACTIONS: u32 = 1 << 16;

/// Whether counterfactuals of one transition that drew the same action share a model row: only
/// where equal inputs give equal outcomes (the module documentation).
pub fn shares_rows(space: ActionSpace, model: &ModelInfo) -> bool {
    matches!(space, ActionSpace::Discrete(n) if n <= MAX_SHARED_ACTIONS) && model.random_node.is_none()
}

/// How many model rows the slot being filled is handed on at. At each end of the pipeline one
/// stage works alone, the reader filling the first slot before the model starts and the
/// writer writing the last after it stops, so the first slots grow from an eighth of a batch,
/// doubling, and the last ones shrink to it, halving what is left; the rest are whole batches.
/// The rows left are estimated from the counterfactuals left, at the rows per counterfactual
/// so far, as counterfactuals share rows.
#[derive(Debug, Clone, Copy)]
struct Pace {
    /// Rows of a whole batch.
    batch: usize,
    /// Counterfactuals of the whole run, and of the slots handed on so far with their rows.
    total: u64,
    sent: u64,
    rows: u64,
    slots: u32,
}

impl Pace {
    fn new(batch: usize, total: u64) -> Pace {
        Pace { batch, total, sent: 0, rows: 0, slots: 0 }
    }

    fn target(&self) -> usize {
        let least = (self.batch / 8).max(1);
        let growing = least.saturating_mul(1 << self.slots.min(16));
        let left = u128::from(self.total.saturating_sub(self.sent));
        let rows_left = if self.sent == 0 { left } else { left * u128::from(self.rows) / u128::from(self.sent) };
        let shrinking = usize::try_from(rows_left.div_ceil(2)).unwrap_or(usize::MAX).max(least);
        growing.min(shrinking).min(self.batch)
    }

    fn handed_on(&mut self, rows: usize, counterfactuals: usize) {
        self.sent += counterfactuals as u64;
        self.rows += rows as u64;
        self.slots = self.slots.saturating_add(1);
    }
}

/// Stage 1: reads records into slots; decodes, checks and expands observed transitions, and
/// for image states decodes the frames into the cache their stacks are assembled from.
struct Reader<'a> {
    dataset: &'a Dataset,
    spec: Spec,
    /// Image states: the frames channel, the cache, and the transition's state and next frame
    /// as model inputs.
    frames: Option<FrameInput>,
    factor: u32,
    seed: u64,
    /// Where counterfactuals of a transition that drew the same discrete action share a row,
    /// the rows taken, per action: `(part, row)`, valid where `part` is that of the
    /// transition's counterfactuals being placed in the slot; empty where rows are not shared.
    row_of: Vec<(u64, u32)>,
    part: u64,
    /// The counterfactual action being placed: its index (discrete) and its model input.
    drawn: Vec<u32>,
    drawn_inputs: Vec<f32>,
    /// Rows per slot; a `Cell`, as [`Reader::hand_over`] counts the slots handed on while the
    /// transition being expanded is borrowed.
    pace: Cell<Pace>,
    /// The transition being expanded, its header, and its observed action as the model sees
    /// it, reused.
    current: proto::Transition,
    header: MessageHeader,
    action: Vec<f32>,
    seen: Seen,
    progress: ProgressBar,
    observed: u64,
    copied: u64,
}

impl Reader<'_> {
    fn run(&mut self, free: Receiver<Slot>, full: SyncSender<Result<Slot>>) {
        yield_to_the_model();
        if let Err(e) = self.fill_all(&free, &full) {
            // The receiver may be gone already, if a later stage failed first.
            let _ = full.send(Err(e));
        }
    }

    fn fill_all(&mut self, free: &Receiver<Slot>, full: &SyncSender<Result<Slot>>) -> Result<()> {
        let mut records = self.dataset.records()?;
        let Ok(mut slot) = free.recv() else { return Ok(()) };
        let mut ahead = VecDeque::new();
        loop {
            if ahead.is_empty() {
                match self.frames.as_ref() {
                    Some(f) => f.read_ahead(&mut records, &mut ahead),
                    None => ahead.extend(records.next().map(|r| r.map(|r| (r, None)))),
                }
            }
            let Some(next) = ahead.pop_front() else { break };
            let (record, frame) = next?;
            self.copied += 1;
            let observed = match &record {
                Record::Message { channel_id, header, data } if *channel_id == self.dataset.transitions_channel => {
                    self.header = *header;
                    decode_transition_into(data, &mut self.current)?;
                    true
                }
                Record::Message { .. } if frame.is_some() => {
                    let (id, frame, png) = frame.expect("matched")?;
                    self.frames.as_mut().expect("frames are decoded for image states").cache.insert_frame(id, frame, png)?;
                    false
                }
                _ => false,
            };
            // The record goes first, so that its counterfactuals are written after it.
            slot.records.push(record);
            if observed {
                match self.expand(slot, &mut records, free, full)? {
                    Some(next) => slot = next,
                    None => return Ok(()), // a later stage stopped; it reports why
                }
            }
            if slot.full(self.pace.get().target()) || slot.records.len() >= MAX_RECORDS_PER_SLOT {
                match self.hand_over(slot, &mut records, free, full)? {
                    Some(next) => slot = next,
                    None => return Ok(()),
                }
            }
        }
        self.hand_over(slot, &mut records, free, full)?;
        Ok(())
    }

    /// Sends `slot` on and takes the next free one; `None` once the later stages are gone.
    fn hand_over(
        &self,
        slot: Slot,
        records: &mut Records,
        free: &Receiver<Slot>,
        full: &SyncSender<Result<Slot>>,
    ) -> Result<Option<Slot>> {
        // Once a slot, not once a transition: the bar redraws a few times a second anyway.
        self.progress.set_position(self.observed);
        let mut pace = self.pace.get();
        pace.handed_on(slot.batch.rows(), slot.cf_rows.len());
        self.pace.set(pace);
        if full.send(Ok(slot)).is_err() {
            return Err(Error::Usage("augmentation stopped".into()));
        }
        Ok(free.recv().ok().map(|mut next| {
            next.spare.drain(..).for_each(|buffer| records.recycle(buffer));
            next
        }))
    }

    /// Checks the transition in `self.current` and adds its `factor - 1` counterfactuals to
    /// `slot`, with a model row for each that does not share one, handing full slots on as it
    /// goes. Returns the slot to go on with (`None` once the later stages are gone).
    fn expand(
        &mut self,
        mut slot: Slot,
        records: &mut Records,
        free: &Receiver<Slot>,
        full: &SyncSender<Result<Slot>>,
    ) -> Result<Option<Slot>> {
        self.action.clear();
        check_transition(&self.current, &self.spec, &mut self.seen, &mut self.action)?;
        if let Some(frames) = self.frames.as_mut() {
            frames.assemble(&self.current)?;
        }
        let t = &self.current;
        let (state, next) = match &self.frames {
            Some(f) => (f.state.as_slice(), f.next.as_slice()),
            None => (t.state.as_slice(), t.next_frame.as_slice()),
        };
        let mut draws = Rng::keyed(self.seed, t.index);
        // The counterfactuals placed, and whether the next one's action is drawn already (it
        // was when it did not fit in the last slot).
        let (per, mut placed, mut drawn) = ((self.factor - 1) as usize, 0, false);
        while placed < per {
            let target = self.pace.get().target();
            if slot.full(target) {
                match self.hand_over(slot, records, free, full)? {
                    Some(next) => slot = next,
                    None => return Ok(None),
                }
                continue;
            }
            // The part of the transition's counterfactuals that fits in this slot; rows are
            // shared within it.
            self.part += 1;
            if slot.used == slot.observed.len() {
                slot.observed.push(Observed::empty());
            }
            let first = slot.cf_rows.len();
            while placed < per && slot.cf_rows.len() < SHARED_PER_ROW * target {
                if !drawn {
                    self.drawn.clear();
                    self.drawn_inputs.clear();
                    draw_actions(self.spec.action_space, &mut draws, t.discrete_action, 1, &mut self.drawn_inputs, &mut self.drawn);
                    drawn = true;
                }
                let action = self.drawn.first().map(|&k| k as usize);
                let shared = action.and_then(|k| self.row_of.get(k)).filter(|&&(part, _)| part == self.part).map(|&(_, row)| row);
                let row = match shared {
                    Some(row) => row,
                    None if slot.batch.rows() < target => {
                        // The observed inputs repeated, with this counterfactual's a'.
                        let row = slot.batch.rows() as u32;
                        slot.batch.push(state, next, &self.action, &self.drawn_inputs);
                        if let Some(taken) = action.and_then(|k| self.row_of.get_mut(k)) {
                            *taken = (self.part, row);
                        }
                        row
                    }
                    None => break,
                };
                slot.cf_rows.push(row);
                slot.cf_indices.extend(action.map(|k| k as u32));
                (placed, drawn) = (placed + 1, false);
            }
            let entry = &mut slot.observed[slot.used];
            entry.copy(&self.header, t);
            (entry.first, entry.count) = (first, slot.cf_rows.len() - first);
            slot.used += 1;
        }
        self.observed += 1;
        Ok(Some(slot))
    }
}

/// An image dataset's frames on their way to the model.
struct FrameInput {
    channel: u16,
    cache: FrameCache,
    /// Threads decoding the PNGs of records read ahead.
    threads: usize,
    /// The transition being expanded: its stack, [N_S * C, H, W], and next frame, [C, H, W].
    state: Vec<f32>,
    next: Vec<f32>,
}

/// A record read ahead, with its frame decoded (id, pixels, PNG) when it is one, or the error that stopped the read.
type AheadRecord = Result<(Record, Option<Result<(u64, Frame, Vec<u8>)>>)>;

/// Frames decoded per read-ahead: a few per thread, so threads start rarely (12 MiB at 128 x 128 RGB).
const FRAMES_AHEAD: usize = 256;

impl FrameInput {
    /// Reads records up to the next [`FRAMES_AHEAD`] frames (or a read error, or the end) into
    /// `ahead` and decodes those frames on `threads` threads. The records keep their order and
    /// each decoding error stays with its record, so the reader meets frames, refusals
    /// included, as a sequential read would.
    fn read_ahead(&self, records: &mut Records, ahead: &mut VecDeque<AheadRecord>) {
        let mut pending = Vec::new();
        while pending.len() < FRAMES_AHEAD && ahead.len() < MAX_RECORDS_PER_SLOT {
            let Some(record) = records.next() else { break };
            let failed = record.is_err();
            if matches!(&record, Ok(Record::Message { channel_id, .. }) if *channel_id == self.channel) {
                pending.push(ahead.len());
            }
            ahead.push_back(record.map(|r| (r, None)));
            if failed {
                break;
            }
        }
        let shape = self.cache.shape();
        let queue = &*ahead;
        let decoded = par_map(pending.len(), self.threads, |i| match &queue[pending[i]] {
            Ok((Record::Message { data, .. }, _)) => decode_frame(data, shape),
            _ => unreachable!("pending holds frame messages"),
        });
        for (&at, frame) in pending.iter().zip(decoded) {
            if let Ok((_, slot)) = &mut ahead[at] {
                *slot = Some(frame);
            }
        }
    }

    /// The model inputs of `t`'s frames, from the cache.
    fn assemble(&mut self, t: &proto::Transition) -> Result<()> {
        self.state.clear();
        self.next.clear();
        for &id in &t.state_frames {
            self.cache.append_pixels(id, &mut self.state, t.index)?;
        }
        self.cache.append_pixels(t.next_frame_id, &mut self.next, t.index)
    }
}

/// One `/ctdg/frames` message: its frame id, pixels and PNG.
fn decode_frame(data: &[u8], shape: FrameShape) -> Result<(u64, Frame, Vec<u8>)> {
    let message = CompressedImage::decode(data).map_err(|e| Error::Data(format!("a frame message does not decode: {e}")))?;
    let id = message.id()?;
    Ok((id, Frame::decode(id, &message.data, shape)?, message.data))
}

/// `f` over `0..n` on up to `threads` scoped threads, a contiguous share each; the results in order.
fn par_map<T: Send>(n: usize, threads: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = threads.clamp(1, n.max(1));
    if threads == 1 {
        return (0..n).map(f).collect();
    }
    let share = n.div_ceil(threads);
    let f = &f;
    std::thread::scope(|scope| {
        let parts: Vec<_> = (0..n)
            .step_by(share)
            .map(|start| scope.spawn(move || (start..(start + share).min(n)).map(f).collect::<Vec<T>>()))
            .collect();
        parts.into_iter().flat_map(|part| part.join().expect("a coding thread panicked")).collect()
    })
}

/// Stage 3: copies each slot's records through, then writes its counterfactuals (with their
/// generated frames first, for image states).
struct Writer {
    output: OutputFile,
    channel: u16,
    /// Image states: the generated frames' channel, shape and first id.
    frames: Option<(u16, FrameShape, u64)>,
    /// Threads encoding a slot's generated frames as PNG.
    threads: usize,
    frame_len: usize,
    action_space: ActionSpace,
    message: proto::Transition,
    buffer: Vec<u8>,
    written: u64,
}

impl Writer {
    fn run(mut self, done: Receiver<Slot>, free: SyncSender<Slot>) -> Result<(OutputFile, u64)> {
        yield_to_the_model();
        for mut slot in done {
            self.write(&slot)?;
            slot.clear();
            // The reader may have finished; its slots are no longer needed then.
            let _ = free.send(slot);
        }
        Ok((self.output, self.written))
    }

    fn write(&mut self, slot: &Slot) -> Result<()> {
        for record in &slot.records {
            self.output.copy(record)?;
        }
        let d = self.frame_len;
        let width = slot.batch.cf_action.len() / slot.batch.rows().max(1);
        let pngs = match self.frames {
            Some((_, shape, _)) => {
                par_map(slot.batch.rows(), self.threads, |row| frames::encode_png(&slot.cf_next_state[row * d..(row + 1) * d], shape))
            }
            None => Vec::new(),
        };
        for source in &slot.observed[..slot.used] {
            for cf in source.first..source.first + source.count {
                let row = slot.cf_rows[cf] as usize;
                let generated = &slot.cf_next_state[row * d..(row + 1) * d];
                let m = &mut self.message;
                m.index = self.written;
                m.episode = source.episode;
                m.step = source.step;
                m.state.clear();
                m.next_frame.clear();
                m.state_frames.clear();
                if let Some((channel, _, first_id)) = self.frames {
                    // The frame goes before the transition that names it (§1.3).
                    let id = first_id + self.written;
                    // Counterfactuals sharing a row each name a frame of their own (§1.4).
                    let image = CompressedImage::png(id, pngs[row].clone(), source.header.log_time);
                    encode_into(&image, &mut self.buffer);
                    let header = MessageHeader {
                        channel_id: channel,
                        sequence: self.written as u32,
                        log_time: source.header.log_time,
                        publish_time: source.header.publish_time,
                    };
                    self.output.write_message(&header, &self.buffer)?;
                    m.state_frames.extend_from_slice(&source.state_frames);
                    m.next_frame_id = id;
                } else {
                    m.state.extend_from_slice(&source.state);
                    m.next_frame.extend_from_slice(generated);
                }
                m.action.clear();
                match self.action_space {
                    ActionSpace::Discrete(_) => m.discrete_action = slot.cf_indices[cf],
                    ActionSpace::Box { .. } => m.action.extend_from_slice(&slot.batch.cf_action[row * width..(row + 1) * width]),
                }
                m.reward = slot.cf_reward[row];
                m.terminated = slot.cf_terminated.as_ref().map_or(source.terminated, |p| p[row] > 0.5);
                m.truncated = source.truncated;
                m.source_index = source.index;
                encode_into(&*m, &mut self.buffer);
                let header = MessageHeader {
                    channel_id: self.channel,
                    sequence: self.written as u32,
                    log_time: source.header.log_time,
                    publish_time: source.header.publish_time,
                };
                self.output.write_message(&header, &self.buffer)?;
                self.written += 1;
            }
        }
        Ok(())
    }
}

/// Non-finite values among a slot's outputs, counted once per counterfactual that would carry
/// them, and the first row holding one.
#[derive(Debug, Default, Clone, Copy)]
struct NonFinite {
    count: u64,
    first_row: Option<usize>,
}

/// Stage 2, on the calling thread: runs the model on a slot, keeps its results there, and
/// counts the non-finite values among them.
fn predict(model: &mut CounterfactualModel, slot: &mut Slot) -> Result<NonFinite> {
    let rows = slot.batch.rows();
    if rows == 0 {
        return Ok(NonFinite::default());
    }
    let prediction = model.predict(&slot.batch)?;
    let mut found = NonFinite { count: 0, first_row: prediction.first_non_finite_row() };
    if found.first_row.is_some() {
        // Counted per counterfactual, as they would have been written, shared rows or not.
        found.count = slot.cf_rows.iter().map(|&r| prediction.non_finite_in_row(r as usize) as u64).sum();
    }
    let copy = |from: &[f32], to: &mut Vec<f32>| {
        to.clear();
        to.extend_from_slice(from);
    };
    copy(prediction.cf_next_state, &mut slot.cf_next_state);
    copy(prediction.cf_reward, &mut slot.cf_reward);
    match prediction.cf_terminated {
        Some(p) => copy(p, slot.cf_terminated.get_or_insert_with(Vec::new)),
        None => slot.cf_terminated = None,
    }
    Ok(found)
}

/// Puts the calling I/O thread in Linux's batch scheduling class: woken by the model handing
/// on a slot, it waits for its turn instead of preempting the model's thread on that core, and
/// its share of the CPU is unchanged. Best effort: where the call is refused, nothing changes.
fn yield_to_the_model() {
    #[cfg(target_os = "linux")]
    // SAFETY: sched_setscheduler only reads `param`; pid 0 is the calling thread.
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_BATCH, &param);
    }
}

/// Slots in circulation: one being read, one at the model, one being written.
const SLOTS: usize = 3;

/// Refuses a factor whose output could not be written: more counterfactuals than a count can
/// hold, or more bytes than the destination's filesystem has free. Each counterfactual
/// carries at least its generated frame and reward, four bytes a float, however well the
/// rest compresses.
fn check_room(dataset: &Dataset, frame_len: usize, options: &AugmentOptions) -> Result<()> {
    let per = u64::from(options.factor - 1);
    // An image's frame is a PNG of at least 57 bytes (signature, IHDR, one IDAT, IEND), about
    // the size of 14 floats, however well it compresses.
    let floats = if dataset.spec.state.numeric_dim().is_some() { frame_len as u64 } else { 14 } + 1;
    let too_many = || {
        Error::Usage(format!(
            "factor {} asks for {} x {per} counterfactuals, more than a 64-bit count holds",
            options.factor, dataset.transitions
        ))
    };
    let count = dataset.transitions.checked_mul(per).ok_or_else(too_many)?;
    let bytes = count.checked_mul(4 * floats).ok_or_else(too_many)?;
    if let Some(free) = free_bytes(&crate::dataset::output_directory(&options.output)) {
        if bytes > free {
            return Err(Error::Usage(format!(
                "factor {} asks for {count} counterfactuals, at least {:.1} GB of output, and the filesystem of {} has {:.1} GB free; choose a smaller factor",
                options.factor,
                bytes as f64 * 1e-9,
                options.output.display(),
                free as f64 * 1e-9
            )));
        }
    }
    Ok(())
}

/// Bytes free to this process on the filesystem of `dir`, if the system says.
fn free_bytes(dir: &std::path::Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let path = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut stat = std::mem::MaybeUninit::<libc::statvfs>::uninit();
    // SAFETY: `path` is NUL-terminated and `stat` is written by a successful call.
    let stat = unsafe {
        if libc::statvfs(path.as_ptr(), stat.as_mut_ptr()) != 0 {
            return None;
        }
        stat.assume_init()
    };
    // The fields' widths differ between platforms.
    #[allow(clippy::useless_conversion)]
    let (blocks, size) = (u64::from(stat.f_bavail), u64::from(stat.f_frsize));
    Some(blocks.saturating_mul(size))
}

/// The frames the cache of an image job holds: `asked`, or by default the dataset's reach.
/// Refused where a transition names a frame never written before it, where a frame id is
/// written twice, or where a transition names a frame further back than `asked` or any cache
/// reaches.
fn cache_capacity(dataset: &Dataset, asked: Option<usize>) -> Result<usize> {
    let reach = dataset.frame_reach.clone().unwrap_or_default();
    if let Some(text) = &reach.bad_id {
        return Err(Error::Data(format!("a frame's `frame_id` is `{text}`, not a decimal frame id (contract §1.3)")));
    }
    if let Some((transition, frame)) = reach.unwritten {
        return Err(Error::Data(format!(
            "observed transition {transition} names frame {frame}, which is not written before it \
             (frames come before the transitions that name them, contract §1.3)"
        )));
    }
    if let Some(frame) = reach.duplicate {
        return Err(Error::Data(format!("frame {frame} is written twice (a frame id names one frame, contract §1.3)")));
    }
    let needed = usize::try_from(reach.reach).unwrap_or(usize::MAX).max(1);
    let too_far = |what: String| {
        let (transition, frame) = reach.furthest.expect("a reach of more than one frame names its transition");
        Error::Usage(format!(
            "observed transition {transition} names frame {frame}, which is among the last {needed} frames written \
             before it but not {what}"
        ))
    };
    match asked {
        _ if needed > MAX_FRAME_CACHE => Err(too_far(format!(
            "among the {MAX_FRAME_CACHE} a cache holds at most; write each frame nearer the transitions that name it"
        ))),
        Some(frames) if frames < needed => Err(too_far(format!(
            "the last {frames}: a frame cache of {needed} or more reaches it, as one left unset does"
        ))),
        Some(frames) => Ok(frames),
        None => Ok(needed),
    }
}

/// Augments `dataset` with `model` into `options.output` (see the module documentation).
/// Checks everything it can before writing; on any failure the output does not appear.
pub fn augment(dataset: &Dataset, model: &mut CounterfactualModel, options: &AugmentOptions) -> Result<AugmentReport> {
    let started = Instant::now();
    if options.factor < 1 {
        return Err(Error::Usage(format!("factor {} is below 1; 1 copies the dataset, 4 quadruples it", options.factor)));
    }
    if !(1..=MAX_BATCH).contains(&options.batch) {
        return Err(Error::Usage(format!("batch {}: a batch has 1 to {MAX_BATCH} rows", options.batch)));
    }
    dataset.spec.check_model(&model.spec)?;
    if let ActionSpace::Discrete(1) = dataset.spec.action_space {
        if options.factor > 1 {
            return Err(Error::Usage("the action space is discrete:1: there is no other action to take".into()));
        }
    }
    // Generated experience (§1.4), or generated frames without it: the output's own channels
    // of those topics would be second ones.
    if let Some(topic) = [COUNTERFACTUALS_TOPIC, COUNTERFACTUAL_FRAMES_TOPIC]
        .into_iter()
        .find(|&topic| dataset.channels.iter().any(|c| c.topic == topic))
    {
        return Err(Error::Usage(format!(
            "{} already has a `{topic}` channel; augment the original dataset instead",
            dataset.path.display()
        )));
    }
    if let Some(frames) = options.frame_cache.filter(|n| !(1..=MAX_FRAME_CACHE).contains(n)) {
        return Err(Error::Usage(format!(
            "frame cache {frames}: a stack is assembled from 1 to {MAX_FRAME_CACHE} cached frames"
        )));
    }
    let model_id = model.info.get("ctdg.model_id").unwrap_or("").to_string();
    let framework = model.info.get("ctdg.framework").unwrap_or("").to_string();
    let backend = model.engine().name();
    let (spec, frame_len) = (model.spec.clone(), model.frame_len());
    let shape = match spec.state {
        StateShape::Image { channels, height, width } => Some(FrameShape { channels, height, width }),
        StateShape::Numeric { .. } => None,
    };
    let rows_per_batch = options.rows_per_batch(&spec);
    let frames = match (shape, dataset.frames_channel) {
        (Some(shape), Some(channel)) => Some(FrameInput {
            channel,
            cache: FrameCache::new(shape, cache_capacity(dataset, options.frame_cache)?),
            threads: backend::cores(),
            state: Vec::new(),
            next: Vec::new(),
        }),
        (Some(_), None) if dataset.transitions > 0 => {
            return Err(Error::Contract(format!(
                "{}: image states, and no `{}` channel holds their frames",
                dataset.path.display(),
                frames::FRAMES_TOPIC
            )))
        }
        _ => None,
    };
    let ids = dataset.free_ids(if shape.is_some() { 2 } else { 1 })?;
    let first_frame_id = shape.map(|_| generated_frame_ids(dataset, options.counterfactuals(dataset))).transpose()?;

    check_room(dataset, frame_len, options)?;
    let mut output = OutputFile::create(&options.output, &[&dataset.path, &model.info.path], &dataset.profile)?;
    output.add_transition_channel(COUNTERFACTUALS_TOPIC, ids[0])?;
    if shape.is_some() {
        output.add_channel(COUNTERFACTUAL_FRAMES_TOPIC, FRAME_SCHEMA, FRAME_DESCRIPTORS, ids[1])?;
    }
    let mut message = proto::Transition { origin: proto::Origin::Counterfactual as i32, ..Default::default() };
    message.generator = model_id.clone();
    let writer = Writer {
        output,
        channel: ids[0].1,
        frames: shape.zip(first_frame_id).map(|(shape, first)| (ids[1].1, shape, first)),
        threads: backend::cores(),
        frame_len,
        action_space: spec.action_space,
        message,
        buffer: Vec::new(),
        written: 0,
    };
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
    let share = shares_rows(spec.action_space, &model.info);
    let mut reader = Reader {
        dataset,
        spec: spec.clone(),
        frames,
        factor: options.factor,
        seed: options.seed,
        row_of: vec![(0, 0); if share { spec.action_width() } else { 0 }],
        part: 0,
        drawn: Vec::new(),
        drawn_inputs: Vec::new(),
        pace: Cell::new(Pace::new(rows_per_batch, options.counterfactuals(dataset))),
        current: proto::Transition::default(),
        header: NO_HEADER,
        action: Vec::new(),
        seen: Seen::new(dataset.transitions),
        progress: progress.clone(),
        observed: 0,
        copied: 0,
    };

    // Three stages over bounded channels: reading and decoding, the model, encoding and
    // writing. Each slot passes through them in order, so the output is the sequential one.
    let (free_tx, free_rx) = sync_channel::<Slot>(SLOTS);
    let (full_tx, full_rx) = sync_channel::<Result<Slot>>(1);
    let (done_tx, done_rx) = sync_channel::<Slot>(1);
    for _ in 0..SLOTS {
        free_tx.send(Slot::new(model.batch())).expect("the channel holds every slot");
    }
    let (mut non_finite, mut first_bad, mut model_rows) = (0u64, None, 0u64);
    let (model_result, written) = std::thread::scope(|scope| {
        let reader_thread = scope.spawn(|| reader.run(free_rx, full_tx));
        let writer_free = free_tx.clone();
        let writer_thread = scope.spawn(move || writer.run(done_rx, writer_free));
        let mut model_result = Ok(());
        for slot in &full_rx {
            let mut slot = match slot.and_then(|slot| options.stop.check().map(|()| slot)) {
                Ok(slot) => slot,
                Err(e) => {
                    model_result = Err(e);
                    break;
                }
            };
            let result = predict(model, &mut slot);
            model_rows += slot.batch.rows() as u64;
            match result {
                Ok(found) if found.count == 0 && non_finite == 0 => {
                    if done_tx.send(slot).is_err() {
                        break; // the writer failed; its error is reported below
                    }
                }
                Ok(found) => {
                    // Nothing of this run will be kept: keep counting, stop writing.
                    non_finite += found.count;
                    if let (None, Some(row)) = (first_bad, found.first_row) {
                        first_bad = slot.source_of(row);
                    }
                    slot.clear();
                    let _ = free_tx.send(slot);
                }
                Err(e) => {
                    model_result = Err(e);
                    break;
                }
            }
        }
        drop(full_rx);
        drop(done_tx);
        drop(free_tx);
        reader_thread.join().expect("the reader panicked");
        (model_result, writer_thread.join().expect("the writer panicked"))
    });
    progress.finish_and_clear();
    model_result?;
    let (mut output, counterfactuals) = written?;
    // Any slot with a non-finite value was left unwritten.
    if non_finite > 0 {
        // Each row of a batch is some counterfactual's, so its source is known.
        return Err(Error::NonFinite { count: non_finite, first_index: first_bad.unwrap_or_default() });
    }
    let record: BTreeMap<String, String> = [
        ("format_version", FORMAT_VERSION.to_string()),
        ("model_id", model_id),
        ("framework", framework),
        ("factor", options.factor.to_string()),
        ("seed", options.seed.to_string()),
        ("backend", backend.to_string()),
        ("observed", reader.observed.to_string()),
        ("counterfactuals", counterfactuals.to_string()),
        ("tool", concat!("ctdg-infer ", env!("CARGO_PKG_VERSION")).to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    // A stop requested while the last batches were written still leaves nothing.
    options.stop.check()?;
    output.write_metadata(AUGMENTATION_RECORD, record)?;
    output.commit()?;
    Ok(AugmentReport {
        output: options.output.clone(),
        observed: reader.observed,
        counterfactuals,
        records_copied: reader.copied,
        model_rows,
        seconds: started.elapsed().as_secs_f64(),
        backend,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn par_map_keeps_the_order_whatever_the_threads() {
        for (n, threads) in [(0, 4), (1, 4), (7, 3), (10, 1), (10, 16), (257, 2)] {
            let ids: Vec<usize> = par_map(n, threads, |i| i * i);
            assert_eq!(ids, (0..n).map(|i| i * i).collect::<Vec<_>>(), "{n} items on {threads} threads");
        }
    }

    /// The slots' sizes over a run of `total` rows in batches of `batch`, as the reader hands
    /// them on (the last one holds what is left).
    fn paced(batch: usize, total: u64) -> Vec<usize> {
        let mut pace = Pace::new(batch, total);
        let mut sizes = Vec::new();
        while pace.sent < total {
            let rows = pace.target().min((total - pace.sent) as usize);
            sizes.push(rows);
            pace.handed_on(rows, rows);
        }
        sizes
    }

    #[test]
    fn slots_grow_from_an_eighth_of_a_batch_and_shrink_back_to_it() {
        assert_eq!(
            paced(4096, 60_000),
            [512, 1024, 2048, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 3632, 1816, 908, 512, 396]
        );
        // A run shorter than the ramp, a batch of one row, and no rows at all.
        assert_eq!(paced(4096, 5000), [512, 1024, 1732, 866, 512, 354]);
        assert_eq!(paced(1, 3), [1, 1, 1]);
        assert!(paced(64, 0).is_empty());
        // Counterfactuals sharing rows two to one: the rows left are estimated at that rate, so
        // the last slots shrink as late as without sharing.
        let mut pace = Pace::new(4096, 120_000);
        let mut sizes = Vec::new();
        while pace.sent < pace.total {
            let rows = pace.target().min((pace.total - pace.sent) as usize / 2);
            sizes.push(rows);
            pace.handed_on(rows, 2 * rows);
        }
        assert_eq!(sizes, paced(4096, 60_000));
        for (batch, total) in [(64, 5000), (4096, 1), (100, 12_345), (4096, 1 << 20)] {
            let sizes = paced(batch, total);
            assert_eq!(sizes.iter().sum::<usize>() as u64, total);
            assert!(sizes.iter().all(|&rows| (1..=batch).contains(&rows)), "{batch}: {sizes:?}");
            assert!(sizes.contains(&batch) || sizes.len() < 8, "{batch} x {total}: never a whole batch");
        }
    }

    #[test]
    fn discrete_draws_are_other_actions_and_cover_them() {
        let mut seen = [0u32; 5];
        for index in 0..2000 {
            let observed = (index % 5) as u32;
            let (mut one_hot, mut indices) = (Vec::new(), Vec::new());
            draw_actions(ActionSpace::Discrete(5), &mut Rng::keyed(7, index), observed, 3, &mut one_hot, &mut indices);
            assert_eq!(one_hot.len(), 15);
            for (row, &k) in indices.iter().enumerate() {
                assert_ne!(k, observed);
                assert_eq!(one_hot[row * 5 + k as usize], 1.0);
                assert_eq!(one_hot[row * 5..row * 5 + 5].iter().sum::<f32>(), 1.0);
                seen[k as usize] += 1;
            }
        }
        // 6000 draws over 5 actions: each near 1200.
        assert!(seen.iter().all(|&n| (1000..1400).contains(&n)), "{seen:?}");
    }

    #[test]
    fn box_draws_stay_in_the_box_and_depend_only_on_the_key() {
        let space = ActionSpace::Box { dim: 6, low: -1.0, high: 1.0 };
        let draw = |index| {
            let (mut values, mut indices) = (Vec::new(), Vec::new());
            draw_actions(space, &mut Rng::keyed(3, index), 0, 4, &mut values, &mut indices);
            assert!(indices.is_empty());
            values
        };
        let (a, b, c) = (draw(42), draw(42), draw(43));
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.len(), 24);
        assert!(a.iter().all(|x| (-1.0..1.0).contains(x)));
        // A box as wide as f32 allows: `high - low` is past f32's range, the draws are not.
        let (low, high) = (-3e38f32, f32::MAX);
        let (mut values, mut indices) = (Vec::new(), Vec::new());
        draw_actions(ActionSpace::Box { dim: 4, low, high }, &mut Rng::keyed(3, 42), 0, 256, &mut values, &mut indices);
        assert!(values.iter().all(|x| (low..=high).contains(x)), "{values:?}");
        assert!(values.iter().any(|&x| x < -1e38) && values.iter().any(|&x| x > 1e38));
    }
}
