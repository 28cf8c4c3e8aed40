//! `ctdg-infer eval`: how good a policy is, online in native environments or offline on a
//! dataset. This is where policies meet environments and datasets.
//!
//! [`rollouts`] runs episodes in a [`VecEnv`] of `parallel` slots: every step it stacks each
//! live slot's observation (with the observation noise of [`RolloutOptions::noise`], which the
//! command line takes from the policy's metadata unless told otherwise, as its training data
//! had), asks the policy for all live slots in one batch, steps them, and resets
//! finished slots with the next episode until the requested number is done. Episode k's
//! initial state and noise depend only on (seed, k), and
//! [`Policy::act_batch`](crate::policy::Policy::act_batch) answers a state alike in a batch of
//! any size, so results do not depend on `parallel`.
//! [`offline`] compares a policy with the actions logged in a dataset.
//!
//! ```no_run
//! use ctdg_infer::{envs, eval, policy::Policy};
//!
//! let mut policy = Policy::load("models/acrobot/cql.onnx".as_ref())?;
//! let noise = policy.spec().noise.clone(); // the contract's `ctdg.noise`, parsed
//! let mut env = envs::make("acrobot", 256)?;
//! let options = eval::RolloutOptions { episodes: 1000, seed: 0, noise, stop: Default::default() };
//! let report = eval::rollouts(&mut policy, env.as_mut(), &options)?;
//! println!("return {:.1} ± {:.1}", report.mean, report.std);
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{path::Path, time::Instant};

use serde::Serialize;

use crate::{
    contract::{Noise, NoiseKind, Seen, COUNTERFACTUALS_TOPIC, TRANSITIONS_TOPIC},
    dataset::{decode_transition_into, Dataset, Record},
    envs::{self, Rng, VecEnv},
    error::{Error, Result},
    policy::{Algo, FrameStack, Policy},
    proto,
    stop::Stop,
};

/// Adds observation noise to a frame before the policy sees it, as its training data had it.
fn add_noise(noise: &Noise, rng: &mut Rng, frame: &mut [f32]) {
    if let Noise::Normal { mean, std, .. } = *noise {
        for x in frame {
            *x += mean + std * rng.normal() as f32;
        }
    }
}

/// How to evaluate online.
#[derive(Debug, Clone)]
pub struct RolloutOptions {
    pub episodes: u64,
    pub seed: u64,
    pub noise: Noise,
    /// Checked before each step of the environments.
    pub stop: Stop,
}

/// Returns over the episodes, and the speed of the whole loop.
#[derive(Debug, Clone, Serialize)]
pub struct RolloutReport {
    pub env: &'static str,
    pub episodes: u64,
    pub parallel: usize,
    pub mean: f64,
    pub std: f64,
    /// The middle return (the mean of the middle two for an even count): Diabetes' 1/Y has no
    /// finite mean, so its mean is a few subjects' and the median the figure to compare.
    pub median: f64,
    pub min: f64,
    pub max: f64,
    pub env_steps: u64,
    pub seconds: f64,
    pub steps_per_second: f64,
    pub noise: Noise,
}

/// The mean, population std and median of `returns` (at least one), which it leaves sorted.
fn summary(returns: &mut [f64]) -> (f64, f64, f64) {
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let variance = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
    returns.sort_unstable_by(f64::total_cmp);
    let half = returns.len() / 2;
    let median = if returns.len() % 2 == 1 { returns[half] } else { (returns[half - 1] + returns[half]) / 2.0 };
    (mean, variance.sqrt(), median)
}

/// Noise draws are keyed like the episode's own, with this salt, so they are a separate stream.
const NOISE_SALT: u64 = 0x6E6F_6973_6521;

/// One slot of the rollout loop.
struct Slot {
    live: bool,
    stack: FrameStack,
    noise: Rng,
    ret: f64,
}

/// Runs `options.episodes` episodes of `policy` in `env` (see the module documentation).
pub fn rollouts(policy: &mut Policy, env: &mut dyn VecEnv, options: &RolloutOptions) -> Result<RolloutReport> {
    let spec = policy.spec().clone();
    let fits = policy.algo() == Algo::D3qn
        && spec.state.numeric_dim() == Some(env.obs_dim())
        && spec.action_space == crate::contract::ActionSpace::Discrete(env.n_actions());
    if !fits {
        return Err(Error::Usage(format!(
            "the {} environment observes {} floats and takes {} discrete actions; the policy, a {} for {}, takes {} floats and `{}`",
            env.id(),
            env.obs_dim(),
            env.n_actions(),
            policy.algo(),
            spec.env,
            spec.state.numeric_dim().map_or("image".to_string(), |d| d.to_string()),
            spec.action_space
        )));
    }
    if options.episodes == 0 {
        return Err(Error::Usage("0 episodes: nothing to evaluate".into()));
    }
    if !matches!(options.noise, Noise::None | Noise::Normal { kind: NoiseKind::Observation, .. }) {
        // Process noise acts inside the simulator: adding values to observations would not
        // replay it. Of the laws, this evaluator draws the normal one.
        return Err(Error::Usage(format!(
            "noise `{}`: this evaluator adds observation noise only (`none` or `observation:normal:MEAN:STD`)",
            options.noise
        )));
    }
    let started = Instant::now();
    let parallel = env.len().min(options.episodes as usize);
    let mut frame = vec![0.0f32; env.obs_dim()];
    let policy_stack = policy.frame_stack();
    let start = |env: &mut dyn VecEnv, i: usize, episode: u64, frame: &mut Vec<f32>| {
        env.reset_one(i, options.seed, episode);
        let mut noise = Rng::keyed(options.seed ^ NOISE_SALT, episode);
        env.observe(i, frame);
        add_noise(&options.noise, &mut noise, frame);
        let mut stack = policy_stack.clone();
        stack.reset(frame);
        Slot { live: true, stack, noise, ret: 0.0 }
    };
    let mut slots: Vec<Slot> = (0..parallel).map(|i| start(env, i, i as u64, &mut frame)).collect();
    let mut next_episode = parallel as u64;
    let (mut returns, mut env_steps) = (Vec::with_capacity(options.episodes.min(1 << 20) as usize), 0u64);
    let (mut states, mut live, mut actions, mut unused) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    while !live_slots(&slots, &mut live).is_empty() {
        options.stop.check()?;
        states.clear();
        for &i in &live {
            states.extend_from_slice(slots[i].stack.state());
        }
        policy.act_batch(&states, &mut actions, &mut unused)?;
        for (&i, &action) in live.iter().zip(&actions) {
            let step = env.step(i, action);
            env_steps += 1;
            let slot = &mut slots[i];
            slot.ret += step.reward;
            if !step.done() {
                env.observe(i, &mut frame);
                add_noise(&options.noise, &mut slot.noise, &mut frame);
                slot.stack.push(&frame);
                continue;
            }
            returns.push(slot.ret);
            if next_episode < options.episodes {
                *slot = start(env, i, next_episode, &mut frame);
                next_episode += 1;
            } else {
                slot.live = false;
            }
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    let (mean, std, median) = summary(&mut returns);
    Ok(RolloutReport {
        env: env.id(),
        episodes: returns.len() as u64,
        parallel,
        mean,
        std,
        median,
        min: returns[0],
        max: returns[returns.len() - 1],
        env_steps,
        seconds,
        steps_per_second: env_steps as f64 / seconds.max(1e-9),
        noise: options.noise.clone(),
    })
}

fn live_slots<'a>(slots: &[Slot], live: &'a mut Vec<usize>) -> &'a [usize] {
    live.clear();
    live.extend(slots.iter().enumerate().filter(|(_, s)| s.live).map(|(i, _)| i));
    live
}

/// A policy against a dataset's logged actions.
#[derive(Debug, Clone, Serialize)]
pub struct OfflineReport {
    pub transitions: u64,
    /// Discrete: share of transitions where the policy picks the logged action.
    pub agreement: Option<f64>,
    /// D3QN: mean of max_a Q(s, a), and of Q(s, a_logged).
    pub mean_max_q: Option<f64>,
    pub mean_logged_q: Option<f64>,
    /// Per action dimension (box) or per action (discrete, as frequencies): the policy's.
    pub policy_action_mean: Vec<f64>,
    /// The same for the logged actions.
    pub logged_action_mean: Vec<f64>,
    /// Box: per dimension, the standard deviation of the policy's actions.
    pub policy_action_std: Vec<f64>,
}

/// Rollouts of an evaluation by default, and environments stepped together.
pub const DEFAULT_EPISODES: u64 = 1000;
/// The most rollouts one evaluation runs: their returns are kept, 8 bytes each.
pub const MAX_EPISODES: u64 = 10_000_000;
pub const DEFAULT_PARALLEL: usize = 256;

/// `ctdg-infer eval`'s rollouts as the command line asks for them: the environment and the
/// observation noise default to the policy's `ctdg.env` and `ctdg.noise`.
#[derive(Debug, Clone)]
pub struct Online {
    pub env: Option<String>,
    /// Environments stepped together, the policy batched across them.
    pub parallel: usize,
    pub episodes: u64,
    pub seed: u64,
    pub noise: Option<Noise>,
    /// Checked before each step of the environments, or each batch of a dataset's states.
    pub stop: Stop,
}

/// What [`evaluate`] measured: rollouts, or the logged transitions of a dataset.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum Evaluation {
    Online(RolloutReport),
    Offline(OfflineReport),
}

/// `ctdg-infer eval`: [`offline`] on the dataset `data` where one is given, else [`rollouts`]
/// in the native environment `online` names (or the policy's).
pub fn evaluate(policy: &mut Policy, data: Option<&Path>, online: &Online) -> Result<Evaluation> {
    if let Some(data) = data {
        let dataset = Dataset::open(data)?;
        return Ok(Evaluation::Offline(offline(policy, &dataset, OFFLINE_BATCH, &online.stop)?));
    }
    let env = online.env.clone().unwrap_or_else(|| policy.spec().env.clone());
    let noise = online.noise.clone().unwrap_or_else(|| policy.spec().noise.clone());
    let mut envs = envs::make(&env, online.parallel)?;
    let options = RolloutOptions { episodes: online.episodes, seed: online.seed, noise, stop: online.stop.clone() };
    Ok(Evaluation::Online(rollouts(policy, envs.as_mut(), &options)?))
}

/// States per policy call of the command's [`offline`]: as many as `augment`'s default batch.
const OFFLINE_BATCH: usize = crate::augment::DEFAULT_BATCH;

/// Evaluates `policy` on every observed transition of `dataset`, in batches of `batch`;
/// `stop` is checked before each. The counterfactuals of an augmented dataset are held to its
/// record too (`Spec::check_generated`), as python_train's reader holds them, though not
/// evaluated on.
pub fn offline(policy: &mut Policy, dataset: &Dataset, batch: usize, stop: &Stop) -> Result<OfflineReport> {
    dataset.spec.check_model(policy.spec())?;
    let algo = policy.algo();
    let width = policy.spec().action_width();
    let mut transition = proto::Transition::default();
    let mut seen = Seen::new(dataset.transitions);
    let generated = dataset.channels.iter().find(|c| c.topic == COUNTERFACTUALS_TOPIC);
    let generated_channel = generated.map(|c| c.id);
    let mut seen_generated = Seen::generated(generated.map_or(0, |c| c.messages));
    let mut acc = Accumulator::new(width);
    let mut logged = Logged::default();
    let mut flush = |policy: &mut Policy, logged: &mut Logged| -> Result<()> {
        if logged.states.is_empty() {
            return Ok(());
        }
        stop.check()?;
        let (mut discrete, mut boxed) = (Vec::new(), Vec::new());
        policy.act_batch(&logged.states, &mut discrete, &mut boxed).map_err(|e| match e {
            Error::NonFiniteAction { output, row, value } => Error::Data(format!(
                "observed transition {}: the policy's output `{output}` is the non-finite value {value}",
                logged.indices[row]
            )),
            other => other,
        })?;
        match algo {
            Algo::D3qn => acc.discrete(&discrete, &logged.discrete, policy.q_values().unwrap_or_default()),
            Algo::Td3 => acc.boxed(&boxed, &logged.boxed),
        }
        logged.clear();
        Ok(())
    };
    for record in dataset.records()? {
        if let Record::Message { channel_id, data, .. } = record? {
            let observed = channel_id == dataset.transitions_channel;
            if !observed && Some(channel_id) != generated_channel {
                continue;
            }
            decode_transition_into(&data, &mut transition)?;
            if !observed {
                dataset.spec.check_generated(&transition, &mut seen_generated, dataset.transitions)?;
                continue;
            }
            // Its shape is the policy's too: the dataset's spec was checked against it.
            dataset.spec.check_transition(&transition, &mut seen)?;
            logged.push(&transition, algo);
            if logged.states.len() >= batch * policy.state_len() {
                flush(policy, &mut logged)?;
            }
        }
    }
    flush(policy, &mut logged)?;
    if acc.n == 0 {
        return Err(Error::Data(format!("{}: no `{TRANSITIONS_TOPIC}` messages to evaluate on", dataset.path.display())));
    }
    Ok(acc.report(algo))
}

/// A batch of [`offline`]'s logged transitions: their states, their logged actions (indices
/// for discrete spaces, values for a box) and their indices, to name one whose action cannot
/// be taken.
#[derive(Default)]
struct Logged {
    states: Vec<f32>,
    discrete: Vec<u32>,
    boxed: Vec<f32>,
    indices: Vec<u64>,
}

impl Logged {
    fn push(&mut self, t: &proto::Transition, algo: Algo) {
        self.states.extend_from_slice(&t.state);
        self.indices.push(t.index);
        match algo {
            Algo::D3qn => self.discrete.push(t.discrete_action),
            Algo::Td3 => self.boxed.extend_from_slice(&t.action),
        }
    }

    fn clear(&mut self) {
        self.states.clear();
        self.discrete.clear();
        self.boxed.clear();
        self.indices.clear();
    }
}

/// Running sums for [`offline`].
struct Accumulator {
    n: u64,
    width: usize,
    agree: u64,
    max_q: f64,
    logged_q: f64,
    policy_sum: Vec<f64>,
    policy_sq: Vec<f64>,
    logged_sum: Vec<f64>,
}

impl Accumulator {
    fn new(width: usize) -> Accumulator {
        Accumulator {
            n: 0,
            width,
            agree: 0,
            max_q: 0.0,
            logged_q: 0.0,
            policy_sum: vec![0.0; width],
            policy_sq: vec![0.0; width],
            logged_sum: vec![0.0; width],
        }
    }

    fn discrete(&mut self, chosen: &[u32], logged: &[u32], q: &[f32]) {
        for (row, (&a, &l)) in chosen.iter().zip(logged).enumerate() {
            let q = &q[row * self.width..(row + 1) * self.width];
            self.n += 1;
            self.agree += (a == l) as u64;
            self.max_q += q[a as usize] as f64;
            self.logged_q += q.get(l as usize).copied().unwrap_or(f32::NAN) as f64;
            self.policy_sum[a as usize] += 1.0;
            if let Some(s) = self.logged_sum.get_mut(l as usize) {
                *s += 1.0;
            }
        }
    }

    fn boxed(&mut self, chosen: &[f32], logged: &[f32]) {
        for (a, l) in chosen.chunks_exact(self.width).zip(logged.chunks_exact(self.width)) {
            self.n += 1;
            for k in 0..self.width {
                self.policy_sum[k] += a[k] as f64;
                self.policy_sq[k] += (a[k] as f64).powi(2);
                self.logged_sum[k] += l[k] as f64;
            }
        }
    }

    fn report(self, algo: Algo) -> OfflineReport {
        let n = self.n as f64;
        let mean = |v: &[f64]| v.iter().map(|s| s / n).collect::<Vec<_>>();
        let policy_action_mean = mean(&self.policy_sum);
        let discrete = algo == Algo::D3qn;
        OfflineReport {
            transitions: self.n,
            agreement: discrete.then(|| self.agree as f64 / n),
            mean_max_q: discrete.then(|| self.max_q / n),
            mean_logged_q: discrete.then(|| self.logged_q / n),
            policy_action_std: if discrete {
                Vec::new()
            } else {
                self.policy_sq.iter().zip(&policy_action_mean).map(|(sq, m)| (sq / n - m * m).max(0.0).sqrt()).collect()
            },
            logged_action_mean: mean(&self.logged_sum),
            policy_action_mean,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_summary_has_the_middle_return_as_median() {
        let mut odd = [3.0, -1.0, 2.0];
        assert_eq!(summary(&mut odd), (4.0 / 3.0, (26.0f64 / 9.0).sqrt(), 2.0));
        assert_eq!(odd, [-1.0, 2.0, 3.0]);
        assert_eq!(summary(&mut [4.0, 1.0, 100.0, 2.0]).2, 3.0);
        assert_eq!(summary(&mut [7.0]), (7.0, 0.0, 7.0));
    }

    #[test]
    fn normal_noise_has_its_mean_and_std() {
        let noise = Noise::Normal { kind: NoiseKind::Observation, mean: 0.5, std: 2.0 };
        let mut rng = Rng::keyed(1, 2);
        let mut values = vec![0.0f32; 100_000];
        add_noise(&noise, &mut rng, &mut values);
        let mean = values.iter().map(|&v| v as f64).sum::<f64>() / values.len() as f64;
        let std = (values.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / values.len() as f64).sqrt();
        assert!((mean - 0.5).abs() < 0.03 && (std - 2.0).abs() < 0.03, "{mean} {std}");
    }
}
