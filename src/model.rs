//! The counterfactual interface (contract §2.1) on top of any [`Engine`]: what the layers below
//! know as a file ([`onnx`](crate::onnx)) and as named tensors ([`backend`]),
//! this layer knows as abduction and prediction on rows of the contract's shapes. It knows
//! nothing of MCAP.
//!
//! [`CounterfactualModel`] checks a model's declared interface against the [`Spec`] before an
//! engine trusts it, then runs [`Batch`]es through the engine into a borrowed [`Prediction`].
//!
//! ```no_run
//! use ctdg_infer::{backend::{BackendChoice, BackendOptions}, model::CounterfactualModel, onnx::ModelInfo};
//!
//! let info = ModelInfo::read("models/acrobot/s-ctdg.onnx".as_ref())?;
//! let spec = info.spec()?;
//! let (mut model, _why) = CounterfactualModel::open(info, spec, BackendChoice::Tract, &BackendOptions::default())?;
//! let mut batch = model.batch(); // [0, N_S, D], [0, D], [0, A], [0, A]
//! batch.push(&[0.0; 12], &[0.0; 6], &[1.0, 0.0, 0.0], &[0.0, 0.0, 1.0]); // one row
//! let out = model.predict(&batch)?;
//! assert_eq!(out.cf_next_state.len(), 6); // [1, D]
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use crate::{
    backend::{self, BackendChoice, BackendOptions, Engine, Input, Output},
    contract::{Spec, StateShape},
    error::{Error, Result},
    onnx::ModelInfo,
};

/// One batch of rows for a counterfactual model, laid out as its inputs (§2.1). A frame is D
/// floats for numeric states, C × H × W pixels in [0, 1] for images.
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, N_S, D]`, or `[B, N_S * C, H, W]`
    pub state: Vec<f32>,
    /// `[B, D]`, or `[B, C, H, W]`
    pub next_state: Vec<f32>,
    /// `[B, A]`
    pub action: Vec<f32>,
    /// `[B, A]`
    pub cf_action: Vec<f32>,
    stack_len: usize,
    frame_len: usize,
    action_width: usize,
}

impl Batch {
    /// An empty batch of states of `stack_len` frames of `frame_len` floats and actions of
    /// `action_width` floats; [`CounterfactualModel::batch`] makes one for a model.
    pub fn new(stack_len: usize, frame_len: usize, action_width: usize) -> Batch {
        Batch {
            state: Vec::new(),
            next_state: Vec::new(),
            action: Vec::new(),
            cf_action: Vec::new(),
            stack_len,
            frame_len,
            action_width,
        }
    }

    pub fn rows(&self) -> usize {
        self.next_state.len() / self.frame_len.max(1)
    }

    pub fn clear(&mut self) {
        self.state.clear();
        self.next_state.clear();
        self.action.clear();
        self.cf_action.clear();
    }

    /// Appends one row. Panics on lengths that disagree with the spec: callers validate data.
    pub fn push(&mut self, state: &[f32], next_state: &[f32], action: &[f32], cf_action: &[f32]) {
        assert_eq!(state.len(), self.stack_len * self.frame_len);
        assert_eq!(next_state.len(), self.frame_len);
        assert_eq!(action.len(), self.action_width);
        assert_eq!(cf_action.len(), self.action_width);
        self.state.extend_from_slice(state);
        self.next_state.extend_from_slice(next_state);
        self.action.extend_from_slice(action);
        self.cf_action.extend_from_slice(cf_action);
    }
}

/// A counterfactual model's outputs for one batch, row-major, borrowed from the engine's
/// reused output buffers.
#[derive(Debug, Clone, Copy)]
pub struct Prediction<'a> {
    /// `[B, D]`
    pub cf_next_state: &'a [f32],
    /// `[B]`
    pub cf_reward: &'a [f32],
    /// `[B]` probabilities, when the model has the optional `cf_terminated` output.
    pub cf_terminated: Option<&'a [f32]>,
}

impl Prediction<'_> {
    /// The non-finite values in row `r`: its next frame, reward and, where present, termination.
    pub fn non_finite_in_row(&self, r: usize) -> usize {
        let d = self.cf_next_state.len() / self.cf_reward.len();
        let terminated = self.cf_terminated.map(|p| &p[r]);
        let row = self.cf_next_state[r * d..(r + 1) * d].iter().chain([&self.cf_reward[r]]).chain(terminated);
        row.filter(|v| !v.is_finite()).count()
    }

    /// The first row holding a non-finite value, if any.
    pub fn first_non_finite_row(&self) -> Option<usize> {
        (0..self.cf_reward.len()).find(|&r| self.non_finite_in_row(r) > 0)
    }
}

/// A counterfactual model (§2.1) of numeric or image states, bound to an engine.
pub struct CounterfactualModel {
    pub info: ModelInfo,
    pub spec: Spec,
    /// One frame's shape after the batch: [D], or [C, H, W].
    frame: Vec<usize>,
    engine: Box<dyn Engine>,
    outputs: Vec<Output>,
}

/// One frame's shape after the batch dimension: [D], or [C, H, W] (§2.1).
fn frame_dims(state: StateShape) -> Vec<usize> {
    match state {
        StateShape::Numeric { dim } => vec![dim],
        StateShape::Image { channels, height, width } => vec![channels, height, width],
    }
}

/// A state's shape after the batch: [N_S, D], or [N_S * C, H, W] (the frames stacked on channels).
fn state_dims(state: StateShape, stack_len: usize) -> Vec<usize> {
    let mut dims = frame_dims(state);
    match state {
        StateShape::Numeric { .. } => dims.insert(0, stack_len),
        StateShape::Image { .. } => dims[0] *= stack_len,
    }
    dims
}

impl CounterfactualModel {
    /// Checks kind, opset, framework and the interface's names and shapes against `spec`.
    pub fn new(info: ModelInfo, spec: Spec, engine: Box<dyn Engine>) -> Result<CounterfactualModel> {
        let names = CounterfactualModel::check(&info, &spec)?;
        Ok(CounterfactualModel::bound(info, spec, engine, names))
    }

    /// The checks of [`CounterfactualModel::new`], then `choice` opened on the graph with
    /// `options` (after them: an engine trusts the declared shapes), for the outputs the
    /// interface reads: another output the graph has (§2.1's optional `noise`, a third party's
    /// own) is neither computed nor asked of the engine's lowering. Returns the model and why
    /// that engine runs it.
    pub fn open(info: ModelInfo, spec: Spec, choice: BackendChoice, options: &BackendOptions) -> Result<(CounterfactualModel, String)> {
        let names = CounterfactualModel::check(&info, &spec)?;
        let options = BackendOptions { outputs: names.iter().map(|n| n.to_string()).collect(), ..options.clone() };
        let selection = backend::open(choice, &info, &options)?;
        Ok((CounterfactualModel::bound(info, spec, selection.engine, names), selection.reason))
    }

    /// The model on `engine`, computing the outputs `names` ([`CounterfactualModel::check`]'s).
    fn bound(info: ModelInfo, spec: Spec, engine: Box<dyn Engine>, names: Vec<&'static str>) -> CounterfactualModel {
        let outputs = names.into_iter().map(Output::named).collect();
        let frame = frame_dims(spec.state);
        CounterfactualModel { info, spec, frame, engine, outputs }
    }

    /// The checks of [`CounterfactualModel::new`], without an engine: run them before
    /// building one, which trusts the declared shapes. Returns the outputs to compute.
    pub fn check(info: &ModelInfo, spec: &Spec) -> Result<Vec<&'static str>> {
        match info.get("ctdg.kind") {
            Some("counterfactual") => {}
            other => {
                return Err(info.error(format!(
                    "`ctdg.kind` is {}, not `counterfactual`: this is not a counterfactual model",
                    other.map_or("absent".to_string(), |k| format!("`{k}`"))
                )))
            }
        }
        // §2.3: the generated experience names its generator (§1.4's `generator`) and the
        // augmentation record its framework; a model without them would write neither.
        match info.get("ctdg.framework") {
            Some("wre-ctdg" | "s-ctdg" | "dynamics") => {}
            other => {
                return Err(info.error(format!(
                    "`ctdg.framework` is {}, not one of `wre-ctdg`, `s-ctdg` and `dynamics`",
                    other.map_or("absent".to_string(), |f| format!("`{}`", f.escape_debug()))
                )))
            }
        }
        if info.get("ctdg.model_id").is_none_or(|id| id.trim().is_empty()) {
            return Err(info.error("`ctdg.model_id` is absent or empty: the counterfactuals would name no generator".into()));
        }
        info.check_opset()?;
        let (frame, state, a) = (frame_dims(spec.state), state_dims(spec.state, spec.stack_len), spec.action_width());
        info.check_tensor("input", "state", &state)?;
        info.check_tensor("input", "next_state", &frame)?;
        info.check_tensor("input", "action", &[a])?;
        info.check_tensor("input", "cf_action", &[a])?;
        // An engine needs a value for every input, and §2.1's four are all a tool has.
        if let Some(other) = info.inputs.iter().find(|t| !["state", "next_state", "action", "cf_action"].contains(&t.name.as_str())) {
            return Err(info.error(format!(
                "input `{}` is not one of §2.1's (state, next_state, action, cf_action), and a tool gives no other",
                other.name.escape_debug()
            )));
        }
        info.check_tensor("output", "cf_next_state", &frame)?;
        info.check_tensor("output", "cf_reward", &[1])?;
        let mut names = vec!["cf_next_state", "cf_reward"];
        if info.output("cf_terminated").is_some() {
            info.check_tensor("output", "cf_terminated", &[1])?;
            names.push("cf_terminated");
        }
        Ok(names)
    }

    pub fn engine(&self) -> &dyn Engine {
        self.engine.as_ref()
    }

    /// Floats in one frame of this model's states: D, or C × H × W.
    pub fn frame_len(&self) -> usize {
        self.spec.state.frame_len()
    }

    /// The shapes of `state` and of `next_state` after the batch: `[N_S, D]` and `[D]`, or
    /// `[N_S * C, H, W]` and `[C, H, W]` (§2.1).
    pub fn input_dims(&self) -> (Vec<usize>, Vec<usize>) {
        (state_dims(self.spec.state, self.spec.stack_len), self.frame.clone())
    }

    /// An empty batch laid out as this model's inputs.
    pub fn batch(&self) -> Batch {
        Batch::new(self.spec.stack_len, self.frame_len(), self.spec.action_width())
    }

    /// Abduction and prediction for every row of `batch` (Algorithm 1 for WRe-CTDG, the
    /// supervised G_sup for S-CTDG: the graph decides, the interface is the same).
    pub fn predict(&mut self, batch: &Batch) -> Result<Prediction<'_>> {
        self.predict_rows(batch.rows(), &batch.state, &batch.next_state, &batch.action, &batch.cf_action)
    }

    /// [`CounterfactualModel::predict`] on `b` rows laid out as a [`Batch`]'s fields, borrowed
    /// from wherever the caller holds them (the Python module: numpy arrays, not copied).
    /// Lengths that disagree with `b` rows are refused.
    pub fn predict_rows(
        &mut self,
        b: usize,
        state: &[f32],
        next_state: &[f32],
        action: &[f32],
        cf_action: &[f32],
    ) -> Result<Prediction<'_>> {
        let a = self.spec.action_width();
        let (frame_len, stack_len) = (self.frame_len(), self.spec.stack_len);
        let lengths = [(state.len(), stack_len * frame_len), (next_state.len(), frame_len), (action.len(), a), (cf_action.len(), a)];
        if lengths.iter().any(|&(len, row)| len != b * row) {
            return Err(Error::Data(format!(
                "a batch of {b} rows needs (state, next_state, action, cf_action) of {:?} floats; got {:?}",
                lengths.map(|(_, row)| b * row),
                lengths.map(|(len, _)| len)
            )));
        }
        let state_shape = [vec![b], state_dims(self.spec.state, stack_len)].concat();
        let next_state_shape = [vec![b], self.frame.clone()].concat();
        let inputs = [
            Input { name: "state", shape: &state_shape, data: state },
            Input { name: "next_state", shape: &next_state_shape, data: next_state },
            Input { name: "action", shape: &[b, a], data: action },
            Input { name: "cf_action", shape: &[b, a], data: cf_action },
        ];
        self.engine.run(&inputs, &mut self.outputs)?;
        let wanted = [b * self.frame_len(), b, b];
        for (output, want) in self.outputs.iter().zip(wanted) {
            if output.data.len() != want {
                return Err(Error::Backend {
                    backend: self.engine.name(),
                    why: format!(
                        "output `{}` has shape {:?} for a batch of {b}; expected {want} values",
                        output.name, output.shape
                    ),
                });
            }
        }
        Ok(Prediction {
            cf_next_state: &self.outputs[0].data,
            cf_reward: &self.outputs[1].data,
            cf_terminated: self.outputs.get(2).map(|o| o.data.as_slice()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{
        backend::{self, BackendChoice, BackendOptions},
        onnx::{Dim, TensorInfo},
    };

    /// Rows borrowed from elsewhere give what the same rows in a [`Batch`] give, and lengths
    /// that disagree with the row count are refused before the engine sees them.
    #[test]
    fn predict_rows_is_predict_on_borrowed_rows_and_checks_lengths() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/acrobot/s-ctdg.onnx");
        let info = ModelInfo::read(&path).unwrap();
        let spec = info.spec().unwrap();
        let engine = backend::open(BackendChoice::Dense, &info, &BackendOptions::default()).unwrap().engine;
        let mut model = CounterfactualModel::new(info, spec, engine).unwrap();
        let (state, next, action, cf) = ([0.5f32; 24], [0.25f32; 12], [1.0, 0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]);
        let mut batch = model.batch();
        batch.push(&state[..12], &next[..6], &action[..3], &cf[..3]);
        batch.push(&state[12..], &next[6..], &action[3..], &cf[3..]);
        let from_batch = model.predict(&batch).unwrap().cf_next_state.to_vec();
        assert_eq!(model.predict_rows(2, &state, &next, &action, &cf).unwrap().cf_next_state, from_batch.as_slice());
        let short = model.predict_rows(2, &state, &next[..6], &action, &cf).unwrap_err().to_string();
        assert!(short.contains("a batch of 2 rows needs") && short.contains("[24, 12, 6, 6]") && short.contains("[24, 6, 6, 6]"), "{short}");
    }

    /// An input beyond §2.1's four, or a symbol after the batch, is refused before any engine
    /// sees the graph: the engines would otherwise differ (ONNX Runtime runs a graph whose extra
    /// input no node reads, tract cannot plan a symbolic frame).
    #[test]
    fn an_interface_beyond_the_contract_is_refused_before_an_engine() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/acrobot/s-ctdg.onnx");
        let info = ModelInfo::read(&path).unwrap();
        let spec = info.spec().unwrap();
        assert_eq!(CounterfactualModel::check(&info, &spec).unwrap(), ["cf_next_state", "cf_reward"]);
        let mut extra = info.clone();
        extra.inputs.push(TensorInfo { name: "temp".into(), dtype: "float", shape: Some(vec![Dim::Symbol("batch".into()), Dim::Fixed(1)]) });
        let why = CounterfactualModel::check(&extra, &spec).unwrap_err().to_string();
        assert!(why.contains("input `temp` is not one of §2.1's"), "{why}");
        let mut symbolic = info.clone();
        symbolic.inputs.iter_mut().find(|t| t.name == "state").unwrap().shape.as_mut().unwrap()[2] = Dim::Symbol("d".into());
        let why = CounterfactualModel::check(&symbolic, &spec).unwrap_err().to_string();
        assert!(why.contains("input `state` has shape [batch, 2, d], where its `ctdg.*` metadata says [batch, 2, 6]"), "{why}");
    }
}
