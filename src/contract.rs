//! The shared vocabulary of the ctdg contract (`CONTRACT.md`, version 1): what a state and an
//! action look like, as both a dataset's `ctdg.dataset` record (§1.1) and a model's
//! `ctdg.*` metadata (§2.3) declare them.
//!
//! [`Spec`] is parsed from either string map ([`Spec::from_dataset_record`] holds a dataset's
//! to the keys only a dataset has) and is what the two halves must agree on;
//! [`Spec::check_model`] names every disagreeing key with both values, and
//! [`Spec::check_transition`] holds an observed transition to the dataset's shape (its `index`
//! and `noise` through [`Seen`]).
//!
//! ```
//! use std::collections::BTreeMap;
//! use ctdg_infer::contract::{ActionSpace, Spec};
//!
//! let record: BTreeMap<String, String> = [
//!     ("format_version", "1"), ("env", "Acrobot-v1"), ("state_kind", "numeric"),
//!     ("state_dim", "6"), ("stack_len", "2"), ("action_space", "discrete:3"),
//!     ("noise", "observation:normal:0.01:1.0"), ("dt", "0.2"),
//! ].into_iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
//! let spec = Spec::from_dataset_record(&record, "ctdg.dataset").unwrap();
//! assert_eq!(spec.action_space, ActionSpace::Discrete(3));
//! assert_eq!(spec.action_width(), 3); // one-hot
//! ```
use std::{collections::BTreeMap, fmt, str::FromStr};

use serde::Serialize;

use crate::{
    error::{Error, Result},
    proto::{Origin, Transition},
};

/// What a pass over a dataset's observed transitions (or its counterfactuals, §1.4) has met:
/// their `index`es and how many values of `noise` they record.
///
/// §1.2 has the indices count the transitions from 0, densely; its "in time order" is read as
/// MCAP's, by `log_time`, which a writer may lay out in any order in the file (§1: "any
/// chunking"), as python_train's reader accepts. So each index must be below the dataset's
/// count and met once, which makes them that count's `0..n` in whatever order the file holds
/// them; a bit per transition. (Image states are also bound by §1.3: a frame comes before the
/// transitions naming it, within `augment`'s frame cache.) The noise u_{t+1} is known to the
/// collector or not (§1.2, field 13), so every transition records as many values as the first
/// met, as python_train's reader requires.
#[derive(Debug, Clone)]
pub struct Seen {
    met: Vec<u64>,
    count: u64,
    noise: Option<usize>,
    /// What the indices count (plural, singular), and the section saying so.
    counted: (&'static str, &'static str, &'static str),
}

impl Seen {
    /// For a dataset of `count` observed transitions (counted in the file, not declared).
    pub fn new(count: u64) -> Seen {
        let counted = ("observed transitions", "transition", "§1.2");
        Seen { met: vec![0; count.div_ceil(64) as usize], count, noise: None, counted }
    }

    /// For a dataset of `count` counterfactuals (§1.4: "`index` counts counterfactuals densely from 0").
    pub fn generated(count: u64) -> Seen {
        Seen { counted: ("counterfactuals", "counterfactual", "§1.4"), ..Seen::new(count) }
    }

    /// Marks `index` met; says why it cannot be one of the dataset's where it is not.
    fn meet(&mut self, index: u64) -> std::result::Result<(), String> {
        let (what, one, section) = self.counted;
        if index >= self.count {
            return Err(format!("the file has {} {what}; `index` counts them from 0, densely ({section})", self.count));
        }
        let (word, bit) = ((index / 64) as usize, 1u64 << (index % 64));
        if self.met[word] & bit != 0 {
            return Err(format!("a second {one} has this index; `index` counts the {what} from 0, densely, each once ({section})"));
        }
        self.met[word] |= bit;
        Ok(())
    }

    /// Says why `noise` values cannot be a transition's where an earlier one recorded another count.
    fn meet_noise(&mut self, noise: usize) -> std::result::Result<(), String> {
        match *self.noise.get_or_insert(noise) {
            first if first != noise => Err(format!(
                "`noise` has {noise} values, an earlier transition's {first}; the noise is known for every \
                 transition or for none (§1.2)"
            )),
            _ => Ok(()),
        }
    }
}

/// The contract version this build reads and writes.
pub const FORMAT_VERSION: &str = "1";

/// Metadata record name of a dataset (§1.1).
pub const DATASET_RECORD: &str = "ctdg.dataset";
/// Metadata record name written by an augmenting tool (§1.4).
pub const AUGMENTATION_RECORD: &str = "ctdg.augmentation";
/// Channel of observed transitions (§1.2).
pub const TRANSITIONS_TOPIC: &str = "/ctdg/transitions";
/// Channel of generated transitions (§1.4).
pub const COUNTERFACTUALS_TOPIC: &str = "/ctdg/counterfactuals";
/// Schema name of both transition channels.
pub const TRANSITION_SCHEMA: &str = "ctdg.Transition";

/// What one frame of state is: `state_kind` with `state_dim` or `image_shape` (§1.1), one
/// value, so a numeric frame cannot lack its dimension nor an image its size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateShape {
    /// `dim` floats, carried in a transition's `state` and `next_frame` (§1.2).
    Numeric { dim: usize },
    /// A `channels` × `height` × `width` image, carried as a frame id (§1.3).
    Image { channels: usize, height: usize, width: usize },
}

/// The most floats one model row may hold ([`Spec::row_floats`]): a row of 8 GiB is no
/// experience a model runs on, and every size computed from a shape stays far from overflowing.
pub const MAX_ROW_FLOATS: usize = 1 << 31;

impl StateShape {
    /// Floats in one frame: D, or C x H x W.
    pub fn frame_len(&self) -> usize {
        match *self {
            StateShape::Numeric { dim } => dim,
            StateShape::Image { channels, height, width } => channels * height * width,
        }
    }

    /// Floats in one numeric frame; `None` for an image.
    pub fn numeric_dim(&self) -> Option<usize> {
        match *self {
            StateShape::Numeric { dim } => Some(dim),
            StateShape::Image { .. } => None,
        }
    }

    /// The contract's keys and values that declare this shape: `state_kind` and `state_dim`, or
    /// `state_kind` and `image_shape`.
    pub fn keys(&self) -> [(&'static str, String); 2] {
        match *self {
            StateShape::Numeric { dim } => [("state_kind", "numeric".into()), ("state_dim", dim.to_string())],
            StateShape::Image { channels, height, width } => {
                [("state_kind", "image".into()), ("image_shape", format!("{channels},{height},{width}"))]
            }
        }
    }
}

/// `numeric, state_dim D` or `image C,H,W`.
impl fmt::Display for StateShape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StateShape::Numeric { dim } => write!(f, "numeric, state_dim {dim}"),
            StateShape::Image { channels, height, width } => write!(f, "image {channels},{height},{width}"),
        }
    }
}

/// Where the exogenous noise of a simulated dataset acts (§1.1 `noise`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseKind {
    /// Added to every observed frame: a policy's evaluation can replay it.
    Observation,
    /// Inside the simulator's transition: only the simulator can replay it.
    Process,
}

/// The noise a dataset was collected under (§1.1 `noise`): `none` (real data), or
/// `KIND:LAW:MEAN:STD`. The contract names no laws; `normal` is the one the collectors draw
/// and `eval` can replay, any other is kept by name. An absent key reads as `none`.
///
/// ```
/// use ctdg_infer::contract::{Noise, NoiseKind};
///
/// let noise: Noise = "observation:normal:0.01:1.0".parse().unwrap();
/// assert_eq!(noise, Noise::Normal { kind: NoiseKind::Observation, mean: 0.01, std: 1.0 });
/// assert_eq!(noise.to_string(), "observation:normal:0.01:1");
/// assert!("observation:normal:0:-1".parse::<Noise>().is_err()); // a negative std
/// assert!("process:normal:0:1e39".parse::<Noise>().is_err()); // infinite as a 32-bit float
/// let other: Noise = "process:laplace:0:0.5".parse().unwrap();
/// assert_eq!(other.to_string(), "process:laplace:0:0.5");
/// ```
#[derive(Debug, Clone, PartialEq)]
pub enum Noise {
    None,
    Normal { kind: NoiseKind, mean: f32, std: f32 },
    /// A law other than `normal`, by the name the file gives it.
    Other { kind: NoiseKind, law: String, mean: f32, std: f32 },
}

impl FromStr for Noise {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let (kind, law) = match parts.as_slice() {
            ["none"] => return Ok(Noise::None),
            ["observation", law, _, _] if !law.is_empty() => (NoiseKind::Observation, *law),
            ["process", law, _, _] if !law.is_empty() => (NoiseKind::Process, *law),
            _ => return Err(format!("`{}` is neither `none` nor `observation|process:LAW:MEAN:STD`", s.escape_debug())),
        };
        match (parts[2].parse::<f32>(), parts[3].parse::<f32>()) {
            (Ok(mean), Ok(std)) if mean.is_finite() && std.is_finite() && std >= 0.0 => Ok(match law {
                "normal" => Noise::Normal { kind, mean, std },
                _ => Noise::Other { kind, law: law.to_string(), mean, std },
            }),
            _ => Err(format!("`{}`: MEAN and STD must be finite numbers, STD >= 0", s.escape_debug())),
        }
    }
}

/// The contract's spelling, which [`Noise::from_str`] reads back.
impl fmt::Display for Noise {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (kind, law, mean, std) = match self {
            Noise::None => return f.write_str("none"),
            Noise::Normal { kind, mean, std } => (kind, "normal", mean, std),
            Noise::Other { kind, law, mean, std } => (kind, law.as_str(), mean, std),
        };
        let kind = match kind {
            NoiseKind::Observation => "observation",
            NoiseKind::Process => "process",
        };
        write!(f, "{kind}:{law}:{mean}:{std}")
    }
}

/// Reports carry the contract's spelling.
impl Serialize for Noise {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

/// `discrete:N` or `box:DIM:LOW:HIGH` (§1.1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum ActionSpace {
    Discrete(u32),
    Box { dim: usize, low: f32, high: f32 },
}

/// The first value of `values`, rows of `row_len` each, that is not finite: its row and the
/// value. Engines differ on NaN, so none is given one, and none is taken from one.
pub fn first_non_finite(values: &[f32], row_len: usize) -> Option<(usize, f32)> {
    values.iter().position(|v| !v.is_finite()).map(|at| (at / row_len.max(1), values[at]))
}

/// A count of the contract's text: ASCII digits alone, as python_train reads it (Rust's own
/// parse would take a sign).
pub(crate) fn count<T: FromStr>(text: &str) -> Option<T> {
    (!text.is_empty() && text.bytes().all(|b| b.is_ascii_digit())).then(|| text.parse().ok()).flatten()
}

impl FromStr for ActionSpace {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let bad = || format!("`{}` is neither `discrete:N` nor `box:DIM:LOW:HIGH`", s.escape_debug());
        match parts.as_slice() {
            ["discrete", n] => match count::<u32>(n) {
                Some(n) if n >= 1 => Ok(ActionSpace::Discrete(n)),
                _ => Err(bad()),
            },
            ["box", dim, low, high] => {
                let (dim, low, high) = (
                    count::<usize>(dim).ok_or_else(bad)?,
                    low.parse::<f32>().map_err(|_| bad())?,
                    high.parse::<f32>().map_err(|_| bad())?,
                );
                if dim == 0 || !(low.is_finite() && high.is_finite() && low < high) {
                    return Err(bad());
                }
                Ok(ActionSpace::Box { dim, low, high })
            }
            _ => Err(bad()),
        }
    }
}

impl fmt::Display for ActionSpace {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ActionSpace::Discrete(n) => write!(f, "discrete:{n}"),
            ActionSpace::Box { dim, low, high } => write!(f, "box:{dim}:{low}:{high}"),
        }
    }
}

/// The shape of experience a dataset holds or a model expects.
#[derive(Debug, Clone, PartialEq)]
pub struct Spec {
    pub env: String,
    pub state: StateShape,
    /// N_S: frames in a state, oldest first.
    pub stack_len: usize,
    pub action_space: ActionSpace,
    pub noise: Noise,
}

impl Spec {
    /// Parses a `ctdg.dataset` record (`prefix` "") or a model's metadata (`prefix` "ctdg.").
    /// `source` names the map in error messages.
    pub fn from_map(map: &BTreeMap<String, String>, prefix: &str, source: &str) -> Result<Spec> {
        let get = |key: &str| map.get(&format!("{prefix}{key}")).map(|v| v.trim());
        let require = |key: &str| {
            get(key).ok_or_else(|| Error::Contract(format!("{source} has no `{prefix}{key}`")))
        };
        let invalid = |key: &str, value: &str, why: &str| {
            // Escaped, as python_train's repr shows them: a control character is named, not printed.
            Error::Contract(format!("{source}: `{prefix}{key}` = `{}` {why}", value.escape_debug()))
        };

        let version = require("format_version")?;
        if version != FORMAT_VERSION {
            return Err(Error::Contract(format!(
                "{source} is contract version `{}`, this ctdg-infer reads version `{FORMAT_VERSION}`",
                version.escape_debug()
            )));
        }
        let positive = |key: &str| -> Result<usize> {
            let value = require(key)?;
            match count::<usize>(value) {
                Some(n) if n > 0 => Ok(n),
                _ => Err(invalid(key, value, "is not a positive integer")),
            }
        };
        let state = match require("state_kind")? {
            "numeric" => StateShape::Numeric { dim: positive("state_dim")? },
            "image" => {
                let value = require("image_shape")?;
                // Every field a number: `3,x,64,64` is no shape. A frame is a PNG (§1.3): 1 to 4 channels.
                let dims: Option<Vec<usize>> = value.split(',').map(|d| count(d.trim())).collect();
                match dims.as_deref() {
                    Some(&[c, h, w]) if (1..=4).contains(&c) && h > 0 && w > 0 => {
                        StateShape::Image { channels: c, height: h, width: w }
                    }
                    _ => return Err(invalid("image_shape", value, "is not `C,H,W` with 1 to 4 channels (a PNG's)")),
                }
            }
            other => return Err(invalid("state_kind", other, "is neither `numeric` nor `image`")),
        };
        let stack_len = positive("stack_len")?;
        let action_text = require("action_space")?;
        let action_space = action_text
            .parse()
            .map_err(|why: String| Error::Contract(format!("{source}: `{prefix}action_space` {why}")))?;
        let noise = match get("noise") {
            None => Noise::None,
            Some(text) => text
                .parse()
                .map_err(|why: String| Error::Contract(format!("{source}: `{prefix}noise` {why}")))?,
        };
        let spec = Spec { env: get("env").unwrap_or("").to_string(), state, stack_len, action_space, noise };
        if spec.row_floats().is_none_or(|n| n > MAX_ROW_FLOATS) {
            return Err(Error::Contract(format!(
                "{source}: a model row of this experience ({stack_len} frames of state, the next frame, two actions of \
                 {} values) holds more than {MAX_ROW_FLOATS} floats",
                spec.action_width()
            )));
        }
        Ok(spec)
    }

    /// Parses a dataset's `ctdg.dataset` record (§1.1) as [`Spec::from_map`] does, holding it
    /// to what §1.1 asks of a dataset alone, as python_train's reader does: every key of the
    /// table present, `dt` a positive number of seconds, and no shape key of the other kind of
    /// state (`state_dim` is absent for image states, `image_shape` for numeric ones). A
    /// model's metadata is read by `from_map` alone: §2.3 gives it no `dt`.
    pub fn from_dataset_record(record: &BTreeMap<String, String>, source: &str) -> Result<Spec> {
        let spec = Spec::from_map(record, "", source)?;
        let missing: Vec<&str> =
            ["env", "noise", "dt"].into_iter().filter(|key| !record.contains_key(*key)).collect();
        if !missing.is_empty() {
            return Err(Error::Contract(format!("{source} has no `{}` (contract §1.1)", missing.join("`, `"))));
        }
        let dt = record["dt"].trim();
        if !dt.parse::<f64>().is_ok_and(|seconds| seconds.is_finite() && seconds > 0.0) {
            return Err(Error::Contract(format!(
                "{source}: `dt` = `{}` is not a positive number of seconds between steps (contract §1.1)",
                dt.escape_debug()
            )));
        }
        let (kind, other) = match spec.state {
            StateShape::Numeric { .. } => ("numeric", "image_shape"),
            StateShape::Image { .. } => ("image", "state_dim"),
        };
        if let Some(value) = record.get(other) {
            return Err(Error::Contract(format!(
                "{source}: `{other}` = `{}` on {kind} states, whose record has none (contract §1.1)",
                value.trim().escape_debug()
            )));
        }
        Ok(spec)
    }

    /// Floats of one model row: N_S + 2 frames (the state, the next frame, the counterfactual
    /// one), both actions, the reward and the termination; `None` where that overflows. A spec
    /// that [`Spec::from_map`] read has at most [`MAX_ROW_FLOATS`].
    pub fn row_floats(&self) -> Option<usize> {
        let frame = match self.state {
            StateShape::Numeric { dim } => dim,
            StateShape::Image { channels, height, width } => channels.checked_mul(height)?.checked_mul(width)?,
        };
        frame.checked_mul(self.stack_len.checked_add(2)?)?.checked_add(self.action_width().checked_mul(2)?)?.checked_add(2)
    }

    /// Width of one action as a model input: one-hot for discrete actions (§2).
    pub fn action_width(&self) -> usize {
        match self.action_space {
            ActionSpace::Discrete(n) => n as usize,
            ActionSpace::Box { dim, .. } => dim,
        }
    }

    /// Refuses an observed transition (§1.2) that does not have this dataset's shape, as
    /// python_train's reader refuses it: an `index` new to `seen`, its `origin` OBSERVED, its
    /// state's floats (and no frame ids) or its frame ids, finite, a finite reward, its action
    /// one of the space's (discrete) or as many finite values as the box has (a logged box
    /// action outside its bounds is data, not a damaged file), finite noise of the count `seen`
    /// has met, and each recorded outcome's action, frame and reward of the same shape.
    pub fn check_transition(&self, t: &Transition, seen: &mut Seen) -> Result<()> {
        let bad = |why: String| Error::Data(format!("observed transition {}: {why}", t.index));
        // Counterfactuals name their source by it, and their draws are keyed by it.
        seen.meet(t.index).map_err(bad)?;
        // Opening a `Dataset` checks origins too; this holds them for a caller reading
        // records itself (a controller's own loop over `Records`).
        check_origin(TRANSITIONS_TOPIC, t).map_err(Error::Data)?;
        self.check_state(t).map_err(bad)?;
        seen.meet_noise(t.noise.len()).map_err(bad)?;
        if let Some(v) = t.noise.iter().find(|v| !v.is_finite()) {
            return Err(bad(format!("`noise` holds the non-finite value {v}")));
        }
        self.check_outcome(&t.next_frame, t.reward, t.discrete_action, &t.action).map_err(bad)?;
        for (k, o) in t.counterfactuals.iter().enumerate() {
            self.check_outcome(&o.next_frame, o.reward, o.discrete_action, &o.action)
                .map_err(|why| bad(format!("its recorded counterfactual {k} (§1.2, field 14): {why}")))?;
        }
        Ok(())
    }

    /// Refuses a counterfactual (§1.4) that python_train's reader refuses: an `index` new to
    /// `seen` (made by [`Seen::generated`]), its `origin` COUNTERFACTUAL, a `source_index`
    /// below the file's count of `observed` transitions, and a state, action, new frame and
    /// reward of the shape [`Spec::check_transition`] holds an observed transition to. Its
    /// `noise` and recorded outcomes are not read: §1.4 gives a counterfactual neither, and
    /// python_train's reader skips them too.
    pub fn check_generated(&self, t: &Transition, seen: &mut Seen, observed: u64) -> Result<()> {
        let bad = |why: String| Error::Data(format!("counterfactual {}: {why}", t.index));
        seen.meet(t.index).map_err(bad)?;
        check_origin(COUNTERFACTUALS_TOPIC, t).map_err(Error::Data)?;
        if t.source_index >= observed {
            return Err(bad(format!(
                "`source_index` {} names no observed transition; the file has {observed} (§1.4)",
                t.source_index
            )));
        }
        self.check_state(t).map_err(bad)?;
        self.check_outcome(&t.next_frame, t.reward, t.discrete_action, &t.action).map_err(bad)
    }

    /// Says why a transition's state does not have this dataset's shape: `stack_len` x
    /// `state_dim` finite floats and no frame ids, or `stack_len` frame ids and no floats.
    fn check_state(&self, t: &Transition) -> std::result::Result<(), String> {
        match self.state {
            StateShape::Image { .. } => {
                if !t.state.is_empty() || !t.next_frame.is_empty() || t.state_frames.len() != self.stack_len {
                    return Err(format!(
                        "an image state names stack_len {} frames in `state_frames` and has no numeric `state` or \
                         `next_frame`; it has {} frame ids and {} and {} floats",
                        self.stack_len,
                        t.state_frames.len(),
                        t.state.len(),
                        t.next_frame.len()
                    ));
                }
            }
            StateShape::Numeric { dim: d } => {
                if t.state.len() != self.stack_len * d {
                    return Err(format!(
                        "`state` has {} floats, the dataset declares stack_len {} x state_dim {d} = {}",
                        t.state.len(),
                        self.stack_len,
                        self.stack_len * d
                    ));
                }
                if !t.state_frames.is_empty() {
                    return Err(format!("`state_frames` names {} frames; a numeric state has none", t.state_frames.len()));
                }
            }
        }
        match t.state.iter().find(|v| !v.is_finite()) {
            Some(v) => Err(format!("`state` holds the non-finite value {v}")),
            None => Ok(()),
        }
    }

    /// Floats of one numeric frame (`state_dim`); none for image states, whose frames are ids.
    fn frame_floats(&self) -> usize {
        self.state.numeric_dim().unwrap_or(0)
    }

    /// Says why an outcome of an action (the observed one, or a recorded counterfactual) does
    /// not have this dataset's shape: its new frame's floats, a finite reward, its action.
    fn check_outcome(&self, next_frame: &[f32], reward: f32, discrete: u32, action: &[f32]) -> std::result::Result<(), String> {
        let d = self.frame_floats();
        if next_frame.len() != d {
            return Err(match self.state {
                StateShape::Numeric { .. } => format!("`next_frame` has {} floats, state_dim is {d}", next_frame.len()),
                StateShape::Image { .. } => {
                    format!("`next_frame` has {} floats; an image state's new frame is `next_frame_id`", next_frame.len())
                }
            });
        }
        if let Some(v) = next_frame.iter().find(|v| !v.is_finite()) {
            return Err(format!("`next_frame` holds the non-finite value {v}"));
        }
        if !reward.is_finite() {
            return Err(format!("`reward` is the non-finite value {reward}"));
        }
        match self.action_space {
            ActionSpace::Discrete(n) if discrete >= n => Err(format!("`discrete_action` {discrete} is outside discrete:{n}")),
            ActionSpace::Box { dim, .. } if action.len() != dim || action.iter().any(|v| !v.is_finite()) => {
                Err(format!("`action` is {action:?}, the box has {dim} finite values"))
            }
            _ => Ok(()),
        }
    }

    /// Refuses a model whose declared shape of experience disagrees with this dataset's
    /// (§2.3), naming every key that differs with both values.
    pub fn check_model(&self, model: &Spec) -> Result<()> {
        let mut differences = Vec::new();
        let mut differ = |key: &str, model_value: String, data_value: String| {
            if model_value != data_value {
                differences.push(format!("{key}: model `{model_value}`, dataset `{data_value}`"));
            }
        };
        // Key by key, a key one side lacks shown as absent.
        let (model_keys, data_keys) = (model.state.keys(), self.state.keys());
        for key in ["state_kind", "state_dim", "image_shape"] {
            let value = |keys: &[(&str, String); 2]| {
                keys.iter().find(|(k, _)| *k == key).map_or("(absent)".to_string(), |(_, v)| v.clone())
            };
            differ(key, value(&model_keys), value(&data_keys));
        }
        differ("stack_len", model.stack_len.to_string(), self.stack_len.to_string());
        // Compared as parsed values, so `box:6:-1:1` and `box:6:-1.0:1.0` agree.
        if model.action_space != self.action_space {
            differences.push(format!(
                "action_space: model `{}`, dataset `{}`",
                model.action_space, self.action_space
            ));
        }
        if differences.is_empty() {
            Ok(())
        } else {
            Err(Error::Mismatch(differences.join("; ")))
        }
    }
}

/// Refuses a transition whose `origin` is not its channel's: OBSERVED on `/ctdg/transitions`
/// (§1.2), COUNTERFACTUAL on `/ctdg/counterfactuals` (§1.4), as python_train's reader does;
/// `topic` is one of the two.
pub fn check_origin(topic: &str, t: &Transition) -> std::result::Result<(), String> {
    let observed = topic == TRANSITIONS_TOPIC;
    let wanted = if observed { Origin::Observed } else { Origin::Counterfactual };
    if t.origin == wanted as i32 {
        return Ok(());
    }
    let origin = Origin::try_from(t.origin).map_or_else(|_| t.origin.to_string(), |o| o.as_str_name().to_string());
    Err(if observed {
        format!(
            "observed transition {}: `origin` is {origin}, on the channel of observed experience (§1.2); generated \
             experience is on `{COUNTERFACTUALS_TOPIC}` (§1.4)",
            t.index
        )
    } else {
        format!("counterfactual {}: `origin` is {origin}, on the channel of generated experience (§1.4)", t.index)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::Outcome;

    #[test]
    fn indices_are_met_once_each_below_the_count_in_any_order() {
        // 130 crosses two words of the bitset.
        let mut seen = Seen::new(130);
        for i in (64..130).rev().chain(0..64) {
            seen.meet(i).unwrap();
        }
        assert!(seen.meet(129).unwrap_err().contains("a second transition has this index"));
        assert!(seen.meet(130).unwrap_err().contains("the file has 130 observed transitions"));
        assert!(Seen::new(0).meet(0).is_err());
    }

    #[test]
    fn noise_and_recorded_outcomes_are_held_to_the_dataset_s_shape() {
        let spec = two_floats_three_actions("process:normal:0:1");
        let outcome = Outcome { discrete_action: 2, next_frame: vec![0.5, 0.5], reward: 1.0, ..Default::default() };
        let t = |index: u64, noise: Vec<f32>, second: Outcome| Transition {
            index,
            state: vec![0.0; 2],
            next_frame: vec![0.0; 2],
            noise,
            counterfactuals: vec![Outcome { discrete_action: 1, ..outcome.clone() }, second],
            ..Default::default()
        };
        let mut seen = Seen::new(8);
        spec.check_transition(&t(0, vec![0.1, 0.2], outcome.clone()), &mut seen).unwrap();
        let refused = |t: Transition, seen: &mut Seen| spec.check_transition(&t, seen).unwrap_err().to_string();
        let why = refused(t(1, vec![0.1], outcome.clone()), &mut seen);
        assert!(why.contains("observed transition 1: `noise` has 1 values, an earlier transition's 2"), "{why}");
        let why = refused(t(2, vec![f32::NAN, 0.0], outcome.clone()), &mut seen);
        assert!(why.contains("`noise` holds the non-finite value NaN"), "{why}");
        let cases = [
            (Outcome { next_frame: vec![0.5], ..outcome.clone() }, "`next_frame` has 1 floats, state_dim is 2"),
            (Outcome { reward: f32::INFINITY, ..outcome.clone() }, "`reward` is the non-finite value inf"),
            (Outcome { discrete_action: 3, ..outcome.clone() }, "`discrete_action` 3 is outside discrete:3"),
        ];
        for (i, (o, needle)) in cases.into_iter().enumerate() {
            let why = refused(t(3 + i as u64, vec![0.0, 0.0], o), &mut seen);
            assert!(why.contains(&format!("its recorded counterfactual 1 (§1.2, field 14): {needle}")), "{why}");
        }
    }

    #[test]
    fn counterfactuals_are_held_to_the_dataset_s_shape_and_their_sources() {
        let spec = two_floats_three_actions("none");
        let good = Transition {
            state: vec![0.0; 2],
            next_frame: vec![0.5; 2],
            discrete_action: 2,
            origin: Origin::Counterfactual as i32,
            source_index: 3,
            ..Default::default()
        };
        // 4 observed transitions, 8 counterfactuals, whose noise and recorded outcomes are not read.
        let mut seen = Seen::generated(8);
        let unread = Transition { noise: vec![f32::NAN], counterfactuals: vec![Outcome::default()], ..good.clone() };
        spec.check_generated(&unread, &mut seen, 4).unwrap();
        let cases = [
            (Transition { index: 0, ..good.clone() }, "counterfactual 0: a second counterfactual has this index"),
            (Transition { index: 8, ..good.clone() }, "the file has 8 counterfactuals; `index` counts them from 0, densely (§1.4)"),
            (Transition { index: 1, origin: Origin::Observed as i32, ..good.clone() }, "counterfactual 1: `origin` is OBSERVED"),
            (Transition { index: 2, source_index: 4, ..good.clone() }, "`source_index` 4 names no observed transition; the file has 4"),
            (Transition { index: 3, state: vec![0.0], ..good.clone() }, "`state` has 1 floats"),
            (Transition { index: 4, state: vec![f32::NAN, 0.0], ..good.clone() }, "`state` holds the non-finite value NaN"),
            (Transition { index: 5, state_frames: vec![1], ..good.clone() }, "`state_frames` names 1 frames"),
            (Transition { index: 6, reward: f32::INFINITY, ..good.clone() }, "`reward` is the non-finite value inf"),
            (Transition { index: 7, discrete_action: 3, ..good.clone() }, "`discrete_action` 3 is outside discrete:3"),
        ];
        for (t, needle) in cases {
            let why = spec.check_generated(&t, &mut seen, 4).unwrap_err().to_string();
            assert!(why.contains(needle), "{why}");
        }
    }

    /// The spec of an Acrobot-like dataset of one frame of 2 floats, 3 actions and `noise`.
    fn two_floats_three_actions(noise: &str) -> Spec {
        let record = map(&[
            ("format_version", "1"),
            ("env", "Acrobot-v1"),
            ("state_kind", "numeric"),
            ("state_dim", "2"),
            ("stack_len", "1"),
            ("action_space", "discrete:3"),
            ("noise", noise),
            ("dt", "0.2"),
        ]);
        Spec::from_dataset_record(&record, "ctdg.dataset").unwrap()
    }

    fn map(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
        pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    fn acrobot(prefix: &str) -> BTreeMap<String, String> {
        [
            ("format_version", "1"),
            ("state_kind", "numeric"),
            ("state_dim", "6"),
            ("stack_len", "2"),
            ("action_space", "discrete:3"),
        ]
        .iter()
        .map(|(k, v)| (format!("{prefix}{k}"), v.to_string()))
        .collect()
    }

    #[test]
    fn action_spaces_parse_and_print() {
        assert_eq!("discrete:3".parse(), Ok(ActionSpace::Discrete(3)));
        assert_eq!(
            "box:6:-1:1".parse(),
            Ok(ActionSpace::Box { dim: 6, low: -1.0, high: 1.0 })
        );
        // Bounds are 32-bit floats (-1e39 is -inf, 1e-50 is 0), N a 32-bit count: python_train
        // reads them so too.
        for bad in ["discrete:0", "discrete:x", "box:6:1:-1", "box:0:-1:1", "box:6:-1", "cont", "box:3:-1e39:1",
            "box:3:0:1e-50", "discrete:4294967296"] {
            assert!(bad.parse::<ActionSpace>().is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn model_and_dataset_maps_agree() {
        let data = Spec::from_map(&acrobot(""), "", "dataset").unwrap();
        let model = Spec::from_map(&acrobot("ctdg."), "ctdg.", "model").unwrap();
        data.check_model(&model).unwrap();
    }

    #[test]
    fn mismatch_names_both_values() {
        let data = Spec::from_map(&acrobot(""), "", "dataset").unwrap();
        let mut other = acrobot("ctdg.");
        other.insert("ctdg.stack_len".into(), "4".into());
        other.insert("ctdg.action_space".into(), "box:6:-1:1".into());
        let model = Spec::from_map(&other, "ctdg.", "model").unwrap();
        let message = data.check_model(&model).unwrap_err().to_string();
        assert!(message.contains("stack_len: model `4`, dataset `2`"), "{message}");
        assert!(message.contains("action_space: model `box:6:-1:1`, dataset `discrete:3`"), "{message}");
    }

    #[test]
    fn state_shapes_and_noise_parse_or_are_refused() {
        let data = Spec::from_map(&acrobot(""), "", "dataset").unwrap();
        assert_eq!(data.state, StateShape::Numeric { dim: 6 });
        assert_eq!(data.noise, Noise::None); // the key is absent
        let mut image = acrobot("");
        image.insert("state_kind".into(), "image".into());
        image.insert("image_shape".into(), "3, 64,64".into());
        image.insert("noise".into(), "process:normal:0:0.5".into());
        let spec = Spec::from_map(&image, "", "dataset").unwrap();
        assert_eq!(spec.state, StateShape::Image { channels: 3, height: 64, width: 64 });
        assert_eq!(spec.noise, Noise::Normal { kind: NoiseKind::Process, mean: 0.0, std: 0.5 });
        // §1.1 names no laws: another is read, by its name
        image.insert("noise".into(), "observation:uniform:0:1".into());
        let law = Spec::from_map(&image, "", "dataset").unwrap().noise;
        assert_eq!(law, Noise::Other { kind: NoiseKind::Observation, law: "uniform".into(), mean: 0.0, std: 1.0 });
        image.insert("noise".into(), "process:normal:0:0.5".into());
        let message = data.check_model(&spec).unwrap_err().to_string();
        assert!(message.contains("state_kind: model `image`, dataset `numeric`"), "{message}");
        assert!(message.contains("state_dim: model `(absent)`, dataset `6`"), "{message}");
        assert!(message.contains("image_shape: model `3,64,64`, dataset `(absent)`"), "{message}");
        for (key, value, why) in [
            ("image_shape", "3,64", "is not `C,H,W`"),
            ("image_shape", "3,x,64,64", "is not `C,H,W`"),
            ("image_shape", "3,64,64,", "is not `C,H,W`"),
            ("image_shape", "5,64,64", "with 1 to 4 channels"),
            ("state_kind", "voxels", "is neither `numeric` nor `image`"),
            ("noise", "sensor:normal:0:1", "is neither `none` nor"),
            ("noise", "observation::0:1", "is neither `none` nor"),
            ("noise", "observation:normal:0:nan", "MEAN and STD must be finite"),
            ("noise", "process:uniform:0:-1", "MEAN and STD must be finite"),
            // Counts are ASCII digits, as python_train reads them: no sign, no other digits.
            ("stack_len", "+2", "is not a positive integer"),
            ("stack_len", "\u{662}", "is not a positive integer"),
            // Shown escaped: U+001F is no whitespace to `trim`, and no digit.
            ("stack_len", "2\u{1f}", "`stack_len` = `2\\u{1f}` is not a positive integer"),
            ("image_shape", "3,+64,64", "is not `C,H,W`"),
            ("action_space", "discrete:+3", "is neither `discrete:N`"),
            ("action_space", "discrete: 3", "is neither `discrete:N`"),
            ("action_space", "box:+6:-1:1", "is neither `discrete:N`"),
        ] {
            let mut bad = image.clone();
            bad.insert(key.into(), value.into());
            let message = Spec::from_map(&bad, "", "dataset").unwrap_err().to_string();
            assert!(message.contains(&format!("`{key}`")) && message.contains(why), "{message}");
        }
    }

    #[test]
    fn a_dataset_record_has_every_key_of_its_table_and_one_shape_key() {
        let mut record = acrobot("");
        record.extend(map(&[("env", "Acrobot-v1"), ("noise", "none"), ("dt", " 2e-1 ")]));
        Spec::from_dataset_record(&record, "dataset").unwrap();
        // A model's metadata has no `dt` (§2.3).
        Spec::from_map(&acrobot("ctdg."), "ctdg.", "model").unwrap();
        for key in ["env", "noise", "dt"] {
            let mut bad = record.clone();
            bad.remove(key);
            let message = Spec::from_dataset_record(&bad, "dataset").unwrap_err().to_string();
            assert!(message.contains(&format!("has no `{key}`")), "{message}");
        }
        for dt in ["0", "-0.2", "NaN", "inf", "0.2s", "", "0,2"] {
            let mut bad = record.clone();
            bad.insert("dt".into(), dt.into());
            let message = Spec::from_dataset_record(&bad, "dataset").unwrap_err().to_string();
            assert!(message.contains("is not a positive number of seconds"), "{dt}: {message}");
        }
        let mut both = record.clone();
        both.insert("image_shape".into(), "3,64,64".into());
        let message = Spec::from_dataset_record(&both, "dataset").unwrap_err().to_string();
        assert!(message.contains("`image_shape` = `3,64,64` on numeric states"), "{message}");
        both.insert("state_kind".into(), "image".into());
        let message = Spec::from_dataset_record(&both, "dataset").unwrap_err().to_string();
        assert!(message.contains("`state_dim` = `6` on image states"), "{message}");
    }

    #[test]
    fn wrong_version_and_missing_keys_are_refused() {
        let mut m = acrobot("");
        m.insert("format_version".into(), "2".into());
        let message = Spec::from_map(&m, "", "dataset").unwrap_err().to_string();
        assert!(message.contains("version `2`"), "{message}");
        let message = Spec::from_map(&map(&[("format_version", "1")]), "", "x").unwrap_err().to_string();
        assert!(message.contains("no `state_kind`"), "{message}");
    }

    /// A shape whose sizes would overflow, or whose one row is past [`MAX_ROW_FLOATS`], is
    /// refused by name where it is read, before any size is computed from it.
    #[test]
    fn a_shape_of_experience_too_large_for_a_row_is_refused() {
        for (key, value) in [
            ("state_dim", "1152921504606846974"),
            ("state_dim", "715827882"),
            ("stack_len", "18446744073709551615"),
            ("action_space", "box:1073741824:-1:1"),
            ("action_space", "discrete:4294967295"),
        ] {
            let mut m = acrobot("");
            m.insert(key.into(), value.into());
            let message = Spec::from_map(&m, "", "dataset").unwrap_err().to_string();
            assert!(message.contains("holds more than 2147483648 floats"), "{key} {value}: {message}");
        }
        let mut image = acrobot("");
        image.remove("state_dim");
        image.insert("state_kind".into(), "image".into());
        image.insert("image_shape".into(), "3,4294967296,4294967296".into());
        let message = Spec::from_map(&image, "", "dataset").unwrap_err().to_string();
        assert!(message.contains("holds more than"), "{message}");
        // Near the largest row allowed: 4 frames of 536 870 910 floats and two one-hot pairs.
        let mut m = acrobot("");
        m.insert("state_dim".into(), "536870910".into());
        m.insert("action_space".into(), "discrete:2".into());
        Spec::from_map(&m, "", "dataset").unwrap();
    }
}
