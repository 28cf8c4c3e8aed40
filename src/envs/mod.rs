//! Native environments for batched policy evaluation: Rust ports of the simulators the datasets
//! come from, so `ctdg-infer eval` can roll a policy out in many environments at once without
//! Python.
//!
//! An [`Env`] is one environment ([`Acrobot`], a port of Gymnasium's `Acrobot-v1`, and
//! [`Diabetes`], the simulated study of Daniel et al. 2013). A [`VecEnv`] is what a rollout
//! loop holds: `len()` slots, each running one episode at a time, observed and stepped slot by
//! slot; [`EnvVec`] is the one implementation, N copies of an [`Env`], and [`make`] builds one
//! by name. Episode k of a run keyed by `seed` is reset from [`Rng::keyed`]`(seed, k)`, so
//! what an episode does depends on neither the slot that runs it nor the batch size.
//!
//! ```
//! use ctdg_infer::envs::{make, VecEnv};
//!
//! let mut envs = make("acrobot", 4)?;
//! envs.reset_all(7); // episodes 0..4 in slots 0..4
//! let mut obs = vec![0.0; envs.obs_dim()];
//! envs.observe(2, &mut obs);
//! let step = envs.step(2, 1); // no torque
//! assert_eq!(step.reward, -1.0);
//! if step.done() {
//!     envs.reset_one(2, 7, 4); // the next episode, whichever slot ran the last one
//! }
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
pub mod acrobot;
pub mod diabetes;

pub use acrobot::{Acrobot, AcrobotVec};
pub use diabetes::{Diabetes, DiabetesVec, Subject};

pub use crate::rng::Rng;
use crate::error::{Error, Result};

/// What one step returned besides the next observation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Step {
    pub reward: f64,
    /// The episode reached a terminal state (Gymnasium's `terminated`).
    pub terminated: bool,
    /// The episode was cut by a time limit (Gymnasium's `truncated`); both may hold at once.
    pub truncated: bool,
}

impl Step {
    /// Whether the episode is over and its slot needs a reset.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// One environment.
pub trait Env: Default + Send {
    /// The environment's `env` value in a dataset record (CONTRACT.md §1.1).
    const ID: &'static str;
    /// Floats in one observation (the contract's `state_dim`).
    const OBS_DIM: usize;
    /// Discrete actions `0..N_ACTIONS`.
    const N_ACTIONS: u32;

    /// Starts an episode from an initial state drawn from `rng`.
    fn reset(&mut self, rng: &mut Rng);
    /// Applies `action` (below [`Env::N_ACTIONS`], or it panics).
    fn step(&mut self, action: u32) -> Step;
    /// Writes the current observation into `out` (exactly [`Env::OBS_DIM`] floats).
    fn observe(&self, out: &mut [f32]);
}

/// Many environments stepped together, as a batched rollout loop sees them: for each live
/// slot, observe, batch the observations into the policy, step each slot with its action,
/// and reset the slots whose episode is [`Step::done`].
pub trait VecEnv: Send {
    /// The environment's `env` value in a dataset record (CONTRACT.md §1.1).
    fn id(&self) -> &'static str;
    /// Slots.
    fn len(&self) -> usize;
    /// Floats in one observation.
    fn obs_dim(&self) -> usize;
    /// Discrete actions `0..n_actions()`.
    fn n_actions(&self) -> u32;
    /// Starts episode `episode` of the run keyed by `seed` in slot `i`.
    fn reset_one(&mut self, i: usize, seed: u64, episode: u64);
    /// Writes slot `i`'s observation into `out` (`obs_dim()` floats).
    fn observe(&self, i: usize, out: &mut [f32]);
    /// Steps slot `i`.
    fn step(&mut self, i: usize, action: u32) -> Step;

    /// Whether there are no slots ([`make`] never builds such a batch).
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Starts episodes `0..len()` of the run keyed by `seed` in slots `0..len()`.
    fn reset_all(&mut self, seed: u64) {
        for i in 0..self.len() {
            self.reset_one(i, seed, i as u64);
        }
    }

    /// Writes every slot's observation into `out` (`len() * obs_dim()` floats, slot-major).
    fn observe_all(&self, out: &mut [f32]) {
        assert_eq!(out.len(), self.len() * self.obs_dim(), "observe_all: wrong buffer length");
        for (i, out) in out.chunks_exact_mut(self.obs_dim()).enumerate() {
            self.observe(i, out);
        }
    }

    /// Steps every slot, `actions[i]` into slot `i`, its result into `steps[i]`.
    fn step_all(&mut self, actions: &[u32], steps: &mut [Step]) {
        assert!(
            actions.len() == self.len() && steps.len() == self.len(),
            "step_all: {} slots, {} actions, {} steps",
            self.len(),
            actions.len(),
            steps.len()
        );
        for (i, (&action, step)) in actions.iter().zip(steps).enumerate() {
            *step = self.step(i, action);
        }
    }
}

/// N environments of one kind in a vector (array of structs): each slot's state is small, and
/// stepping one slot alone, as a rollout with finished slots does, stays cheap.
#[derive(Debug, Clone)]
pub struct EnvVec<E> {
    envs: Vec<E>,
}

impl<E: Env> EnvVec<E> {
    /// `n` environments, to be reset before their first step.
    pub fn new(n: usize) -> EnvVec<E> {
        EnvVec { envs: (0..n).map(|_| E::default()).collect() }
    }
}

impl<E: Env> VecEnv for EnvVec<E> {
    fn id(&self) -> &'static str {
        E::ID
    }

    fn len(&self) -> usize {
        self.envs.len()
    }

    fn obs_dim(&self) -> usize {
        E::OBS_DIM
    }

    fn n_actions(&self) -> u32 {
        E::N_ACTIONS
    }

    fn reset_one(&mut self, i: usize, seed: u64, episode: u64) {
        self.envs[i].reset(&mut Rng::keyed(seed, episode));
    }

    fn observe(&self, i: usize, out: &mut [f32]) {
        self.envs[i].observe(out);
    }

    fn step(&mut self, i: usize, action: u32) -> Step {
        self.envs[i].step(action)
    }
}

/// A batch of `n` environments named `name`: `acrobot` (or `Acrobot-v1`) or `diabetes` (or
/// `Diabetes-Daniel2013`), the contract's names being accepted so a dataset's or model's `env`
/// can be passed as is.
pub fn make(name: &str, n: usize) -> Result<Box<dyn VecEnv>> {
    if n == 0 {
        return Err(Error::Usage("an environment batch needs at least one slot".into()));
    }
    match name {
        "acrobot" | Acrobot::ID => Ok(Box::new(AcrobotVec::new(n))),
        "diabetes" | Diabetes::ID => Ok(Box::new(DiabetesVec::new(n))),
        _ => Err(Error::Usage(format!(
            "unknown environment `{name}`: the native ones are acrobot ({}) and diabetes ({})",
            Acrobot::ID,
            Diabetes::ID
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Steps a batch of `n` and `n` lone environments with the same actions, resetting
    /// finished slots with fresh episode numbers, and requires identical results.
    fn batch_equals_singles<E: Env>(n: usize, steps: usize) {
        let seed = 11;
        let mut batch = EnvVec::<E>::new(n);
        batch.reset_all(seed);
        let mut singles: Vec<E> = (0..n)
            .map(|i| {
                let mut env = E::default();
                env.reset(&mut Rng::keyed(seed, i as u64));
                env
            })
            .collect();
        let mut policy = Rng::keyed(99, 0);
        let (mut actions, mut results) = (vec![0; n], vec![Step::default(); n]);
        let (mut batch_obs, mut single_obs) = (vec![0.0; n * E::OBS_DIM], vec![0.0; E::OBS_DIM]);
        let mut next_episode = n as u64;
        for _ in 0..steps {
            for a in &mut actions {
                *a = (policy.next_u64() % E::N_ACTIONS as u64) as u32;
            }
            batch.step_all(&actions, &mut results);
            batch.observe_all(&mut batch_obs);
            for (i, env) in singles.iter_mut().enumerate() {
                assert_eq!(env.step(actions[i]), results[i]);
                env.observe(&mut single_obs);
                assert_eq!(single_obs, batch_obs[i * E::OBS_DIM..][..E::OBS_DIM]);
                if results[i].done() {
                    batch.reset_one(i, seed, next_episode);
                    env.reset(&mut Rng::keyed(seed, next_episode));
                    next_episode += 1;
                }
            }
        }
        assert!(next_episode > n as u64, "no episode ended: the resets went untested");
    }

    #[test]
    fn a_batch_steps_as_its_environments_alone() {
        batch_equals_singles::<Acrobot>(5, 1200);
        batch_equals_singles::<Diabetes>(5, 20);
    }

    /// Runs episode `episode` in slot `slot` of a batch of `n` and returns its observations
    /// under a fixed action sequence.
    fn episode_trace(name: &str, n: usize, slot: usize, episode: u64) -> Vec<f32> {
        let mut envs = make(name, n).unwrap();
        envs.reset_all(3);
        envs.reset_one(slot, 3, episode);
        let mut trace = vec![0.0; envs.obs_dim()];
        envs.observe(slot, &mut trace);
        let mut obs = trace.clone();
        for t in 0..40 {
            if envs.step(slot, t % envs.n_actions()).done() {
                break;
            }
            envs.observe(slot, &mut obs);
            trace.extend_from_slice(&obs);
        }
        trace
    }

    #[test]
    fn an_episode_depends_only_on_seed_and_number() {
        for name in ["acrobot", "diabetes"] {
            let first = episode_trace(name, 3, 2, 10);
            assert_eq!(first, episode_trace(name, 8, 5, 10), "{name}: other slot and batch size");
            assert_eq!(first, episode_trace(name, 1, 0, 10), "{name}: a batch of one");
            assert_ne!(first, episode_trace(name, 3, 2, 11), "{name}: another episode");
        }
        // reset_all is reset_one with episode = slot.
        let (mut all, mut one) = (make("diabetes", 4).unwrap(), make("diabetes", 4).unwrap());
        all.reset_all(5);
        for i in 0..4 {
            one.reset_one(3 - i, 5, 3 - i as u64);
        }
        let (mut a, mut b) = (vec![0.0; 12], vec![0.0; 12]);
        for _ in 0..2 {
            all.step_all(&[1, 0, 1, 1], &mut [Step::default(); 4]);
            one.step_all(&[1, 0, 1, 1], &mut [Step::default(); 4]);
            all.observe_all(&mut a);
            one.observe_all(&mut b);
            assert_eq!(a, b);
        }
    }

    #[test]
    fn make_knows_both_names_of_each_environment_and_refuses_others() {
        for (name, id, obs_dim, n_actions) in [
            ("acrobot", "Acrobot-v1", 6, 3),
            ("Acrobot-v1", "Acrobot-v1", 6, 3),
            ("diabetes", "Diabetes-Daniel2013", 3, 2),
            ("Diabetes-Daniel2013", "Diabetes-Daniel2013", 3, 2),
        ] {
            let envs = make(name, 2).unwrap();
            assert_eq!(
                (envs.id(), envs.len(), envs.obs_dim(), envs.n_actions()),
                (id, 2, obs_dim, n_actions)
            );
        }
        let unknown = make("CartPole-v1", 2).err().unwrap().to_string();
        assert!(unknown.contains("CartPole-v1") && unknown.contains("acrobot"), "{unknown}");
        assert!(make("acrobot", 0).err().unwrap().to_string().contains("at least one"));
    }

    #[test]
    fn draws_have_their_laws() {
        let mut rng = Rng::keyed(1, 2);
        let n = 100_000;
        let (mut sum, mut sum_sq, mut max) = (0.0, 0.0, 0.0f64);
        for _ in 0..n {
            let u = rng.uniform();
            assert!((0.0..1.0).contains(&u));
            max = max.max(u);
            let z = rng.normal();
            sum += z;
            sum_sq += z * z;
        }
        let (mean, var) = (sum / n as f64, sum_sq / n as f64 - (sum / n as f64).powi(2));
        // Standard errors 1/sqrt(n) = 0.003 for the mean, sqrt(2/n) = 0.0045 for the variance.
        assert!(mean.abs() < 0.015 && (var - 1.0).abs() < 0.025, "mean {mean}, variance {var}");
        assert!(max > 0.9999);
    }
}
