//! Policies inside controllers: a contract §2.2 policy model (offline D3QN, plain or with CQL's
//! regulariser, or TD3 or TD3+BC, exported by `python_train`), loaded once and asked for an
//! action at every control step.
//!
//! [`Policy::load`] runs one state at a time on the [dense engine](crate::backend::dense) when the
//! graph is a chain of fully connected layers, as the thesis' policies are: its buffers are
//! sized at load, so [`Policy::act`] makes no allocation. Other graphs of dense layers run on the
//! batched dense engine (its buffers sized at the first call and reused), the rest on tract, and every
//! batch on tract (pure Rust all, no shared library to ship with a controller);
//! [`Policy::load_with`] picks tract, ONNX Runtime or the dense engine for both; [`Policy::engine`]
//! says which and why. [`Policy::act_batch`] serves vectorised evaluation.
//! [`FrameStack`] keeps the last N_S frames the policy's state is made of: a controller pushes
//! each raw frame into it.
//!
//! ```no_run
//! use ctdg_infer::policy::{Action, Policy};
//!
//! let mut policy = Policy::load("models/acrobot/cql.onnx".as_ref())?;
//! let mut frames = policy.frame_stack();
//! frames.reset(&[1.0, 0.0, 1.0, 0.0, 0.0, 0.0]); // first frame, repeated N_S times
//! match policy.act(frames.state())? {
//!     Action::Discrete(a) => println!("torque index {a}"),
//!     Action::Box(values) => println!("{values:?}"),
//! }
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::path::Path;

use crate::{
    backend::{self, BackendChoice, BackendOptions, Engine, Input, Output},
    contract::{first_non_finite, ActionSpace, Spec},
    error::{Error, Result},
    onnx::ModelInfo,
};

/// What a policy decided for one state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action<'a> {
    Discrete(u32),
    /// As the graph computes it: within the action box for the policies `python_train` exports,
    /// whose Tanh is scaled to it (a graph of another's is not clipped).
    Box(&'a [f32]),
}

/// The two policy interfaces of contract §2.2, named by the thesis' algorithms (§3.2.1). The
/// offline variants export the same graphs: `cql` (D3QN with the CQL regulariser) is a
/// [`Algo::D3qn`], `td3bc` (TD3+BC) a [`Algo::Td3`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algo {
    /// Dueling double DQN: `q_values` `[B, n]` and the argmax `action` `[B]` (int64).
    D3qn,
    /// TD3's actor: `action` [B, A] within the box.
    Td3,
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Algo::D3qn => "Q-network",
            Algo::Td3 => "actor",
        })
    }
}

/// A loaded policy model.
pub struct Policy {
    pub info: ModelInfo,
    spec: Spec,
    algo: Algo,
    /// Built for one state exactly: the controller's path.
    single: Box<dyn Engine>,
    /// Which engine `single` is, and why.
    reason: String,
    /// Built on the first batch call, with a symbolic batch.
    batched: Option<Box<dyn Engine>>,
    choice: BackendChoice,
    options: BackendOptions,
    /// `q_values` for D3QN, `action` for TD3: both are float32, so one engine call path serves.
    outputs: [Output; 1],
    shape: [usize; 3],
}

impl Policy {
    /// Loads a policy for a controller: single states on the dense engines if the graph is one of
    /// dense layers, on tract otherwise ([`Policy::engine`] says which and why); batches on tract
    /// (on the dense engines in a build without the `tract` feature: [`backend::PORTABLE`]).
    pub fn load(path: &Path) -> Result<Policy> {
        Policy::build(path, backend::PORTABLE, &BackendOptions { threads: Some(1), ..Default::default() }, true)
    }

    /// Loads a policy on the backend `choice`, for single states and batches alike.
    pub fn load_with(path: &Path, choice: BackendChoice, options: &BackendOptions) -> Result<Policy> {
        Policy::build(path, choice, options, false)
    }

    /// The checks of [`Policy::load`] before an engine is built, which trusts the declared
    /// shapes: the contract's policy interface (§2.2). Returns the spec, the algorithm and the
    /// output it reads.
    pub fn check(info: &ModelInfo) -> Result<(Spec, Algo, &'static str)> {
        let bad = |why: String| info.error(why);
        if info.get("ctdg.kind") != Some("policy") {
            return Err(bad(format!(
                "`ctdg.kind` is {}, not `policy`",
                info.get("ctdg.kind").map_or("absent".to_string(), |k| format!("`{k}`"))
            )));
        }
        info.check_opset()?;
        let spec = info.spec()?;
        let Some(dim) = spec.state.numeric_dim() else {
            return Err(bad("image-state policies are not supported by this version of ctdg-infer".into()));
        };
        // D3QN's float output is `q_values`; its int64 `action` is the same argmax, taken here.
        let (algo, output) = match (info.get("ctdg.algo"), spec.action_space) {
            (Some("d3qn" | "cql"), ActionSpace::Discrete(_)) => (Algo::D3qn, "q_values"),
            (Some("td3" | "td3bc"), ActionSpace::Box { .. }) => (Algo::Td3, "action"),
            (algo, space) => {
                return Err(bad(format!(
                    "`ctdg.algo` {} with action space `{space}`: expected d3qn or cql with a discrete space, td3 or td3bc with a box",
                    algo.map_or("absent".to_string(), |a| format!("`{a}`"))
                )))
            }
        };
        if info.input("state").is_none() || info.output(output).is_none() {
            return Err(bad(format!("a {algo} needs input `state` and output `{output}` (contract §2.2)")));
        }
        if let Some(other) = info.inputs.iter().find(|t| t.name != "state") {
            return Err(bad(format!("input `{}` besides `state`: a policy is given its state only (contract §2.2)", other.name.escape_debug())));
        }
        info.check_tensor("input", "state", &[spec.stack_len, dim])?;
        info.check_tensor("output", output, &[spec.action_width()])?;
        Ok((spec, algo, output))
    }

    fn build(path: &Path, choice: BackendChoice, options: &BackendOptions, dense: bool) -> Result<Policy> {
        let info = ModelInfo::read(path)?;
        let (spec, algo, output) = Policy::check(&info)?;
        let dim = spec.state.numeric_dim().expect("checked: numeric states");
        // Both engines compute the one output the policy reads (D3QN's argmax is taken here).
        let outputs = vec![output.to_string()];
        let one = BackendOptions { fixed_batch: Some(1), outputs: outputs.clone(), ..options.clone() };
        let (single, reason) = match dense.then(|| backend::open(BackendChoice::Dense, &info, &one)) {
            Some(Ok(selection)) => (selection.engine, selection.reason),
            refused => {
                let selection = backend::open(choice, &info, &one)?;
                let why = match refused {
                    Some(Err(refusal)) => format!("{}: {refusal}", selection.engine.name()),
                    // The selection's own reason: `auto`'s rule, or why `ort` went without CUDA.
                    _ => selection.reason,
                };
                (selection.engine, why)
            }
        };
        let shape = [1, spec.stack_len, dim];
        let options = BackendOptions { fixed_batch: None, outputs, ..options.clone() };
        Ok(Policy { info, spec, algo, single, reason, batched: None, choice, options, outputs: [Output::named(output)], shape })
    }

    /// An empty stack of this policy's frames, to feed it observations one at a time.
    pub fn frame_stack(&self) -> FrameStack {
        FrameStack::new(self.shape[1], self.shape[2])
    }

    pub fn spec(&self) -> &Spec {
        &self.spec
    }

    pub fn algo(&self) -> Algo {
        self.algo
    }

    /// The engine behind [`Policy::act`] (`dense`, `tract`, `ort-cpu`, ...) and why it was chosen.
    pub fn engine(&self) -> (&'static str, &str) {
        (self.single.name(), &self.reason)
    }

    /// Width of one state: N_S × D floats.
    pub fn state_len(&self) -> usize {
        self.shape[1] * self.shape[2]
    }

    /// Runs `states` on the engine for one state (`single`, [`Policy::act`]'s) or for batches:
    /// a batch of one row stays on the batch engine, so that what a state gets in a batch does
    /// not depend on how many others share it (the two plans may round apart by an ulp, and a
    /// near-tie of Q-values then flips the action).
    fn run(&mut self, states: &[f32], single: bool) -> Result<()> {
        let n = self.state_len();
        if n == 0 || states.is_empty() || !states.len().is_multiple_of(n) {
            return Err(Error::Data(format!(
                "a state of this policy is {n} floats (stack_len {} x state_dim {}); got {}",
                self.shape[1],
                self.shape[2],
                states.len()
            )));
        }
        // Engines differ on NaN (tract's tanh returns a finite value): none is given one.
        if let Some((row, value)) = first_non_finite(states, n) {
            return Err(Error::NonFiniteState { row, value });
        }
        self.shape[0] = states.len() / n;
        let engine = if single && self.shape[0] == 1 {
            &mut self.single
        } else {
            match &mut self.batched {
                Some(engine) => engine,
                slot => slot.insert(backend::open(self.choice, &self.info, &self.options)?.engine),
            }
        };
        engine.run(&[Input { name: "state", shape: &self.shape, data: states }], &mut self.outputs)?;
        // A graph whose output width the file leaves symbolic is held to the metadata here.
        let (rows, out, width) = (self.shape[0], &self.outputs[0], self.spec.action_width());
        if out.data.len() != rows * width {
            return Err(Error::Backend {
                backend: engine.name(),
                why: format!(
                    "output `{}` has shape {:?} for {rows} state(s); the policy's action space needs {width} values per state",
                    out.name, out.shape
                ),
            });
        }
        if let Some((row, value)) = first_non_finite(&out.data, width) {
            return Err(Error::NonFiniteAction { output: out.name.clone(), row, value });
        }
        Ok(())
    }

    /// The action for one state (`state_len` floats, oldest frame first).
    pub fn act(&mut self, state: &[f32]) -> Result<Action<'_>> {
        let n = self.state_len();
        if n > 0 && state.len() > n && state.len().is_multiple_of(n) {
            return Err(Error::Data(format!("act takes one state; got {} states (act_batch takes several)", state.len() / n)));
        }
        self.run(state, true)?;
        let out = &self.outputs[0].data;
        Ok(match self.algo {
            Algo::D3qn => Action::Discrete(argmax(out)),
            Algo::Td3 => Action::Box(out),
        })
    }

    /// Actions for a batch of states laid end to end. Discrete actions go to `discrete`, box
    /// actions (A floats each) to `boxed`; both are cleared first.
    pub fn act_batch(&mut self, states: &[f32], discrete: &mut Vec<u32>, boxed: &mut Vec<f32>) -> Result<()> {
        self.run(states, false)?;
        discrete.clear();
        boxed.clear();
        let out = &self.outputs[0].data;
        match self.algo {
            Algo::D3qn => discrete.extend(out.chunks_exact(self.spec.action_width()).map(argmax)),
            Algo::Td3 => boxed.extend_from_slice(out),
        }
        Ok(())
    }

    /// Q-values of the last call, [rows, n] (D3QN only).
    pub fn q_values(&self) -> Option<&[f32]> {
        (self.algo == Algo::D3qn).then_some(self.outputs[0].data.as_slice())
    }
}

/// The first index of the largest value (as `argmax` in numpy and torch).
fn argmax(values: &[f32]) -> u32 {
    let mut best = 0;
    for (i, v) in values.iter().enumerate() {
        if *v > values[best] {
            best = i;
        }
    }
    best as u32
}

/// The last N_S frames, oldest first: the state a policy takes (contract §1.2: an episode
/// starts with its first frame repeated).
#[derive(Debug, Clone)]
pub struct FrameStack {
    frames: Vec<f32>,
    dim: usize,
}

impl FrameStack {
    /// A stack of `stack_len` frames of `dim` floats; [`Policy::frame_stack`] makes one for a policy.
    pub fn new(stack_len: usize, dim: usize) -> FrameStack {
        FrameStack { frames: vec![0.0; stack_len * dim], dim }
    }

    /// Starts an episode: every slot holds `first`.
    pub fn reset(&mut self, first: &[f32]) {
        assert_eq!(first.len(), self.dim, "a frame has state_dim floats");
        for slot in self.frames.chunks_exact_mut(self.dim) {
            slot.copy_from_slice(first);
        }
    }

    /// Drops the oldest frame and appends `frame`.
    pub fn push(&mut self, frame: &[f32]) {
        assert_eq!(frame.len(), self.dim, "a frame has state_dim floats");
        self.frames.copy_within(self.dim.., 0);
        let at = self.frames.len() - self.dim;
        self.frames[at..].copy_from_slice(frame);
    }

    pub fn state(&self) -> &[f32] {
        &self.frames
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_stack_pads_then_shifts() {
        let mut stack = FrameStack::new(3, 2);
        stack.reset(&[1.0, 2.0]);
        assert_eq!(stack.state(), &[1.0, 2.0, 1.0, 2.0, 1.0, 2.0]);
        stack.push(&[3.0, 4.0]);
        stack.push(&[5.0, 6.0]);
        assert_eq!(stack.state(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        stack.push(&[7.0, 8.0]);
        assert_eq!(stack.state(), &[3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
    }

    /// A Q-network whose file leaves the output's width symbolic is refused as it loads, and one
    /// that declares no shape for it is held to its action space when it runs: this one computes
    /// its three Q-values twice over.
    #[test]
    fn an_output_wider_than_the_action_space_is_an_error() {
        use crate::onnx::pb;
        use prost::Message;
        let mut model = pb::ModelProto::decode(&*std::fs::read("models/acrobot/cql.onnx").unwrap()).unwrap();
        let graph = model.graph.as_mut().unwrap();
        let last = graph.node.iter_mut().find(|n| n.output.iter().any(|o| o == "q_values")).unwrap();
        last.output.iter_mut().filter(|o| *o == "q_values").for_each(|o| *o = "q_once".into());
        let axis = pb::AttributeProto { name: "axis".into(), i: Some(1), r#type: Some(2), ..Default::default() };
        graph.node.push(pb::NodeProto {
            input: vec!["q_once".into(), "q_once".into()],
            output: vec!["q_values".into()],
            op_type: "Concat".into(),
            attribute: vec![axis],
            ..Default::default()
        });
        let declared = graph.output.iter_mut().find(|o| o.name == "q_values").unwrap();
        let tensor = declared.r#type.as_mut().unwrap().tensor_type.as_mut().unwrap();
        tensor.shape.as_mut().unwrap().dim[1] = pb::Dimension { dim_value: None, dim_param: Some("n".into()) };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wide.onnx");
        std::fs::write(&path, model.encode_to_vec()).unwrap();
        let err = Policy::load(&path).err().unwrap().to_string();
        assert!(err.contains("output `q_values` has shape [batch, n], where its `ctdg.*` metadata says [batch, 3]"), "{err}");

        let declared = model.graph.as_mut().unwrap().output.iter_mut().find(|o| o.name == "q_values").unwrap();
        declared.r#type.as_mut().unwrap().tensor_type.as_mut().unwrap().shape = None;
        std::fs::write(&path, model.encode_to_vec()).unwrap();
        let mut policy = Policy::load(&path).unwrap();
        let state = vec![0.5; policy.state_len()];
        let err = policy.act(&state).expect_err("six values for three actions").to_string();
        assert!(err.contains("needs 3 values per state"), "{err} ({:?})", policy.engine());
        let (mut discrete, mut boxed) = (Vec::new(), Vec::new());
        let err = policy.act_batch(&[state.clone(), state].concat(), &mut discrete, &mut boxed).err().unwrap().to_string();
        assert!(err.contains("for 2 state(s)"), "{err}");
    }

    /// `act` takes one state: two laid end to end are refused, not answered with the argmax over
    /// both rows' Q-values.
    #[test]
    fn act_refuses_more_than_one_state() {
        let mut policy = Policy::load("models/acrobot/cql.onnx".as_ref()).unwrap();
        let err = policy.act(&vec![0.5; 2 * policy.state_len()]).err().unwrap().to_string();
        assert!(err.contains("act takes one state; got 2 states"), "{err}");
        assert!(policy.act(&vec![0.5; policy.state_len()]).is_ok());
    }

    /// A policy is given its state only (§2.2): an input beyond it is refused as the file loads.
    #[test]
    fn an_input_besides_the_state_is_refused() {
        use crate::onnx::pb;
        use prost::Message;
        let mut model = pb::ModelProto::decode(&*std::fs::read("models/acrobot/cql.onnx").unwrap()).unwrap();
        let graph = model.graph.as_mut().unwrap();
        let mut extra = graph.input[0].clone();
        extra.name = "goal".into();
        graph.input.push(extra);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("goal.onnx");
        std::fs::write(&path, model.encode_to_vec()).unwrap();
        let err = Policy::load(&path).err().unwrap().to_string();
        assert!(err.contains("input `goal` besides `state`"), "{err}");
    }

    /// A policy loaded on a backend keeps the selection's reason: `auto`'s rule, not a bare
    /// "asked for", and where the dense engines refused a controller's graph, why.
    #[test]
    fn a_policy_says_why_its_engine_was_chosen() {
        let path = std::path::Path::new("models/acrobot/cql.onnx");
        let options = BackendOptions { threads: Some(1), ..Default::default() };
        let policy = Policy::load_with(path, BackendChoice::Auto, &options).unwrap();
        let (engine, reason) = policy.engine();
        let chosen = backend::open(BackendChoice::Auto, &policy.info, &BackendOptions { fixed_batch: Some(1), outputs: vec!["q_values".into()], ..options })
            .unwrap();
        assert_eq!((engine, reason), (chosen.engine.name(), chosen.reason.as_str()));
        assert!(!reason.contains("asked for"), "{reason}");
    }

    #[test]
    fn argmax_takes_the_first_of_ties() {
        assert_eq!(argmax(&[0.0, 2.0, 2.0, -1.0]), 1);
        assert_eq!(argmax(&[5.0]), 0);
    }
}
