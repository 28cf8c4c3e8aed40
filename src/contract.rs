//! The shared vocabulary of the ctdg contract (`CONTRACT.md`, version 1): what a state and an
//! action look like, as both a dataset's `ctdg.dataset` record (§1.1) and a model's
//! `ctdg.*` metadata (§2.3) declare them.
//!
//! [`Spec`] is parsed from either string map and is what the two halves must agree on;
//! [`Spec::check_model`] names every disagreeing key with both values.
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
//! let spec = Spec::from_map(&record, "", "ctdg.dataset").unwrap();
//! assert_eq!(spec.action_space, ActionSpace::Discrete(3));
//! assert_eq!(spec.action_width(), 3); // one-hot
//! ```
use std::{collections::BTreeMap, fmt, str::FromStr};

use serde::Serialize;

use crate::error::{Error, Result};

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

/// What one frame of state is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StateKind {
    Numeric,
    Image,
}

impl fmt::Display for StateKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            StateKind::Numeric => "numeric",
            StateKind::Image => "image",
        })
    }
}

/// `discrete:N` or `box:DIM:LOW:HIGH` (§1.1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum ActionSpace {
    Discrete(u32),
    Box { dim: usize, low: f32, high: f32 },
}

impl FromStr for ActionSpace {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let bad = || format!("`{s}` is neither `discrete:N` nor `box:DIM:LOW:HIGH`");
        match parts.as_slice() {
            ["discrete", n] => match n.parse::<u32>() {
                Ok(n) if n >= 1 => Ok(ActionSpace::Discrete(n)),
                _ => Err(bad()),
            },
            ["box", dim, low, high] => {
                let (dim, low, high) = (
                    dim.parse::<usize>().map_err(|_| bad())?,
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
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Spec {
    pub env: String,
    pub state_kind: StateKind,
    /// Floats in one numeric frame (`None` for images).
    pub state_dim: Option<usize>,
    /// C, H, W of one image frame (`None` for numeric states).
    pub image_shape: Option<[usize; 3]>,
    /// N_S: frames in a state, oldest first.
    pub stack_len: usize,
    pub action_space: ActionSpace,
    pub noise: String,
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
            Error::Contract(format!("{source}: `{prefix}{key}` = `{value}` {why}"))
        };

        let version = require("format_version")?;
        if version != FORMAT_VERSION {
            return Err(Error::Contract(format!(
                "{source} is contract version `{version}`, this ctdg-infer reads version `{FORMAT_VERSION}`"
            )));
        }
        let state_kind = match require("state_kind")? {
            "numeric" => StateKind::Numeric,
            "image" => StateKind::Image,
            other => return Err(invalid("state_kind", other, "is neither `numeric` nor `image`")),
        };
        let positive = |key: &str| -> Result<usize> {
            let value = require(key)?;
            match value.parse::<usize>() {
                Ok(n) if n > 0 => Ok(n),
                _ => Err(invalid(key, value, "is not a positive integer")),
            }
        };
        let (state_dim, image_shape) = match state_kind {
            StateKind::Numeric => (Some(positive("state_dim")?), None),
            StateKind::Image => {
                let value = require("image_shape")?;
                let dims: Vec<usize> =
                    value.split(',').filter_map(|d| d.trim().parse().ok()).collect();
                match dims.as_slice() {
                    [c, h, w] if *c > 0 && *h > 0 && *w > 0 => (None, Some([*c, *h, *w])),
                    _ => return Err(invalid("image_shape", value, "is not `C,H,W`")),
                }
            }
        };
        let stack_len = positive("stack_len")?;
        let action_text = require("action_space")?;
        let action_space = action_text
            .parse()
            .map_err(|why: String| Error::Contract(format!("{source}: `{prefix}action_space` {why}")))?;
        Ok(Spec {
            env: get("env").unwrap_or("").to_string(),
            state_kind,
            state_dim,
            image_shape,
            stack_len,
            action_space,
            noise: get("noise").unwrap_or("").to_string(),
        })
    }

    /// Width of one action as a model input: one-hot for discrete actions (§2).
    pub fn action_width(&self) -> usize {
        match self.action_space {
            ActionSpace::Discrete(n) => n as usize,
            ActionSpace::Box { dim, .. } => dim,
        }
    }

    /// Refuses a model whose declared shape of experience disagrees with this dataset's
    /// (§2.3), naming every key that differs with both values.
    pub fn check_model(&self, model: &Spec) -> Result<()> {
        let show_shape = |s: &Option<[usize; 3]>| match s {
            Some([c, h, w]) => format!("{c},{h},{w}"),
            None => "(absent)".to_string(),
        };
        let show_dim = |d: &Option<usize>| d.map_or("(absent)".to_string(), |d| d.to_string());
        let mut differences = Vec::new();
        let mut differ = |key: &str, model_value: String, data_value: String| {
            if model_value != data_value {
                differences.push(format!("{key}: model `{model_value}`, dataset `{data_value}`"));
            }
        };
        differ("state_kind", model.state_kind.to_string(), self.state_kind.to_string());
        differ("state_dim", show_dim(&model.state_dim), show_dim(&self.state_dim));
        differ("image_shape", show_shape(&model.image_shape), show_shape(&self.image_shape));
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

#[cfg(test)]
mod tests {
    use super::*;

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
        for bad in ["discrete:0", "discrete:x", "box:6:1:-1", "box:0:-1:1", "box:6:-1", "cont"] {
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
    fn wrong_version_and_missing_keys_are_refused() {
        let mut m = acrobot("");
        m.insert("format_version".into(), "2".into());
        let message = Spec::from_map(&m, "", "dataset").unwrap_err().to_string();
        assert!(message.contains("version `2`"), "{message}");
        let message = Spec::from_map(&map(&[("format_version", "1")]), "", "x").unwrap_err().to_string();
        assert!(message.contains("no `state_kind`"), "{message}");
    }
}
