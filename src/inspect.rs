//! `ctdg-infer inspect`: what a model or a dataset declares, for people and for scripts.
//!
//! [`inspect`] tells the two apart by their first bytes (MCAP magic or not; a piped dataset is
//! read once), then builds a [`Report`] that prints as text or serialises to JSON. A model's
//! report ends with its [`ContractCheck`]: whether the tool for its `ctdg.kind` takes it.
//!
//! ```no_run
//! let report = ctdg_infer::inspect::inspect("models/acrobot/demo.mcap".as_ref())?;
//! println!("{report}");
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{collections::BTreeMap, fmt, path::Path};

use serde::Serialize;

use crate::{
    dataset::{ChannelSummary, Dataset, FrameReach, Source},
    error::{Error, Result},
    model::CounterfactualModel,
    onnx::{ModelInfo, TensorInfo, NOT_ONNX},
    policy::Policy,
};

/// Whether the tool for a model's `ctdg.kind` takes it, by the checks that tool makes before it
/// builds an engine: [`CounterfactualModel::check`] for `augment`, [`Policy::check`] for `eval`
/// and controllers. A counterfactual model's agreement with a dataset is `augment`'s to check.
#[derive(Debug, Serialize)]
pub struct ContractCheck {
    /// `augment` or `eval`; none where `ctdg.kind` is neither `counterfactual` nor `policy`.
    pub tool: Option<&'static str>,
    pub accepted: bool,
    /// Why it is refused.
    pub why: Option<String>,
}

impl ContractCheck {
    fn of(info: &ModelInfo) -> ContractCheck {
        let (tool, checked) = match info.get("ctdg.kind") {
            Some("counterfactual") => (Some("augment"), info.spec().and_then(|spec| CounterfactualModel::check(info, &spec)).map(drop)),
            Some("policy") => (Some("eval"), Policy::check(info).map(drop)),
            kind => {
                let kind = kind.map_or("absent".to_string(), |k| format!("`{}`", k.escape_debug()));
                (None, Err(info.error(format!("`ctdg.kind` is {kind}: augment takes `counterfactual`, eval `policy`"))))
            }
        };
        let why = checked.err().map(|e| match e {
            // A refusal of the file's own, without the path the report names already.
            Error::Model { why, .. } => why,
            other => other.to_string(),
        });
        ContractCheck { tool, accepted: why.is_none(), why }
    }
}

impl fmt::Display for ContractCheck {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.tool, &self.why) {
            (Some("augment"), None) => write!(f, "augment takes it (its agreement with a dataset is checked as it augments)"),
            (Some(tool), None) => write!(f, "{tool} takes it"),
            (Some(tool), Some(why)) => write!(f, "{tool} refuses it: {why}"),
            (None, why) => write!(f, "neither augment nor eval takes it: {}", why.as_deref().unwrap_or_default()),
        }
    }
}

#[derive(Debug, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Report {
    Model {
        path: String,
        opset: Option<i64>,
        producer: String,
        /// The `ctdg.*` keys.
        contract: BTreeMap<String, String>,
        /// Any other metadata.
        other_metadata: BTreeMap<String, String>,
        inputs: Vec<TensorInfo>,
        outputs: Vec<TensorInfo>,
        /// The first node whose outputs are not a function of the inputs alone
        /// ([`ModelInfo::random_node`]).
        random_node: Option<String>,
        contract_check: ContractCheck,
    },
    Dataset {
        path: String,
        profile: String,
        /// The `ctdg.dataset` record.
        dataset: BTreeMap<String, String>,
        transitions: u64,
        /// Image states: how far back the transitions name their frames, the frame cache
        /// `augment` holds by default.
        #[serde(skip_serializing_if = "Option::is_none")]
        frame_reach: Option<FrameReach>,
        channels: Vec<ChannelSummary>,
        /// First and last message log times, nanoseconds.
        start_ns: Option<u64>,
        end_ns: Option<u64>,
        metadata: Vec<String>,
        attachments: u64,
    },
}

pub fn inspect(path: &Path) -> Result<Report> {
    if path.is_dir() {
        return Err(Error::Usage(format!("{} is a directory, not a dataset or model file", path.display())));
    }
    // Opened once: a pipe's bytes, read to tell the kinds apart, are kept for the dataset.
    let source = Source::open(path)?;
    if source.is_mcap()? {
        let d = Dataset::from_source(source)?;
        return Ok(Report::Dataset {
            path: path.display().to_string(),
            profile: d.profile,
            dataset: d.record,
            transitions: d.transitions,
            frame_reach: d.frame_reach,
            channels: d.channels,
            start_ns: d.time_span.map(|s| s.0),
            end_ns: d.time_span.map(|s| s.1),
            metadata: d.metadata_names,
            attachments: d.attachments,
        });
    }
    // A pipe that is not MCAP may well be a model: its error says why it cannot be read as one,
    // not that it is neither.
    let regular = std::fs::metadata(path).is_ok_and(|m| m.is_file());
    let info = ModelInfo::read(path).map_err(|e| match e {
        Error::Model { path, why } if regular && why.starts_with(NOT_ONNX) => {
            Error::Model { path, why: format!("neither an MCAP dataset nor an ONNX model: {why}") }
        }
        other => other,
    })?;
    let contract_check = ContractCheck::of(&info);
    let (contract, other_metadata) = info.metadata.into_iter().partition(|(k, _)| k.starts_with("ctdg."));
    Ok(Report::Model {
        path: path.display().to_string(),
        opset: info.opset,
        producer: info.producer,
        contract,
        other_metadata,
        inputs: info.inputs,
        outputs: info.outputs,
        random_node: info.random_node,
        contract_check,
    })
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let map = |f: &mut fmt::Formatter<'_>, m: &BTreeMap<String, String>| -> fmt::Result {
            let width = m.keys().map(|k| k.len()).max().unwrap_or(0);
            m.iter().try_for_each(|(k, v)| writeln!(f, "  {k:width$}  {v}"))
        };
        let tensors = |f: &mut fmt::Formatter<'_>, ts: &[TensorInfo]| -> fmt::Result {
            ts.iter().try_for_each(|t| writeln!(f, "  {:14} {:7} {}", t.name, t.dtype, t.shape_text()))
        };
        match self {
            Report::Model { path, opset, producer, contract, other_metadata, inputs, outputs, random_node, contract_check } => {
                writeln!(f, "model {path}")?;
                writeln!(f, "opset {}, producer {producer}", opset.map_or("?".into(), |o| o.to_string()))?;
                writeln!(f, "contract metadata:{}", if contract.is_empty() { " (none)" } else { "" })?;
                map(f, contract)?;
                if !other_metadata.is_empty() {
                    writeln!(f, "other metadata:")?;
                    map(f, other_metadata)?;
                }
                writeln!(f, "inputs:")?;
                tensors(f, inputs)?;
                writeln!(f, "outputs:")?;
                tensors(f, outputs)?;
                if let Some(why) = random_node {
                    writeln!(f, "not a function of its inputs alone: {why}; augment gives each counterfactual a row of its own")?;
                }
                write!(f, "contract: {contract_check}")
            }
            Report::Dataset { path, profile, dataset, transitions, frame_reach, channels, start_ns, end_ns, metadata, attachments } => {
                writeln!(f, "dataset {path} (profile `{profile}`)")?;
                writeln!(f, "ctdg.dataset:")?;
                map(f, dataset)?;
                writeln!(f, "observed transitions: {transitions}")?;
                if let Some(r) = frame_reach {
                    write!(f, "frames: {}, named up to {} back (augment's frame cache)", r.frames, r.reach)?;
                    if let Some((t, id)) = r.unwritten {
                        write!(f, "; transition {t} names frame {id}, not written before it")?;
                    }
                    if let Some(id) = r.duplicate {
                        write!(f, "; frame {id} is written twice")?;
                    }
                    if let Some(text) = &r.bad_id {
                        write!(f, "; a frame's frame_id is `{text}`, not a decimal id")?;
                    }
                    writeln!(f)?;
                }
                writeln!(f, "channels:")?;
                for c in channels {
                    writeln!(f, "  {:4} {:28} {:22} {:9} {} messages", c.id, c.topic, c.schema, c.message_encoding, c.messages)?;
                }
                match (start_ns, end_ns) {
                    (Some(a), Some(b)) => writeln!(
                        f,
                        "time span: {:.3} s to {:.3} s ({:.3} s)",
                        *a as f64 * 1e-9,
                        *b as f64 * 1e-9,
                        (*b - *a) as f64 * 1e-9
                    )?,
                    _ => writeln!(f, "time span: no messages")?,
                }
                writeln!(f, "metadata records: {}", metadata.join(", "))?;
                write!(f, "attachments: {attachments}")
            }
        }
    }
}
