//! The simulated type-II diabetes study of Daniel et al. (2013) as a two-decision MDP, with
//! the equations this project fixes for it: the Python collector implements the same ones, so
//! they are the contract between the two (and `tests/data/make_env_fixtures.py` holds a NumPy
//! reference of them).
//!
//! A [`Subject`] is drawn at reset: an unobserved confounder U0 ~ Bernoulli(0.4), and the
//! exogenous terms u_L ~ Uniform(0, 1) and ε ~ Normal(0, 0.2). The state is [visit, previous
//! action, last measurement], s0 = [0, 0, 0]. Treatment A0 at visit 0 sets the measurement
//! L1 = 1[u_L < 0.25 + 0.3·A0 − 0.2·U0 − 0.05·A0·U0], s1 = [1, A0, L1], reward 0; treatment
//! A1 at visit 1 sets the outcome Y = 2.5 − 0.5·A0 − 0.75·A1 + 0.2·A0·A1 − U0 + ε (log HbA1c
//! at visit 2), s2 = [2, A1, Y], reward 1/Y, and the episode terminates. Given a subject,
//! every action sequence's outcome is determined ([`Subject::l1`], [`Subject::y`]): these are
//! the exact counterfactuals, with E[Y(a0, a1)] = 2.1 − 0.5·a0 − 0.75·a1 + 0.2·a0·a1.
//! The behaviour policy that `python_train`'s collector draws the datasets' actions from is
//! [`Diabetes::behaviour_p1`] here, for a controller or a test that acts as the data did:
//! A0 ~ Bernoulli(0.5), A1 ~ Bernoulli(0.4 + 0.5·A0 − 0.3·L1 − 0.4·A0·L1).
//!
//! ```
//! use ctdg_infer::envs::{Diabetes, Env, Subject};
//!
//! let subject = Subject { u0: true, u_l: 0.1, eps: 0.05 };
//! let mut env = Diabetes::default();
//! env.set_subject(subject);
//! assert_eq!(env.step(1).reward, 0.0); // L1 = 1: 0.1 < 0.25 + 0.3 - 0.2 - 0.05
//! let last = env.step(0);
//! assert!(last.terminated);
//! let y = subject.y(1, 0); // 2.5 - 0.5 - 1 + 0.05
//! assert!((last.reward - 1.0 / y).abs() < 1e-12);
//! ```
use super::{Env, EnvVec, Rng, Step};

/// Many subjects, for [`VecEnv`](super::VecEnv).
pub type DiabetesVec = EnvVec<Diabetes>;

/// One subject's exogenous terms, which fix the outcome of every action sequence.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Subject {
    /// U0, the unobserved confounder.
    pub u0: bool,
    /// u_L, the uniform behind the measurement L1.
    pub u_l: f64,
    /// ε, the outcome's noise.
    pub eps: f64,
}

impl Subject {
    /// U0 ~ Bernoulli(0.4), u_L ~ Uniform(0, 1), ε ~ Normal(0, 0.2), in that order.
    pub fn draw(rng: &mut Rng) -> Subject {
        Subject { u0: rng.uniform() < 0.4, u_l: rng.uniform(), eps: 0.2 * rng.normal() }
    }

    /// L1, the measurement at visit 1, under treatment `a0` (0 or 1).
    pub fn l1(&self, a0: u32) -> u32 {
        let (a0, u0) = (indicator(a0), f64::from(u8::from(self.u0)));
        u32::from(self.u_l < 0.25 + 0.3 * a0 - 0.2 * u0 - 0.05 * a0 * u0)
    }

    /// Y, the log HbA1c at visit 2, under treatments `a0` and `a1` (each 0 or 1).
    pub fn y(&self, a0: u32, a1: u32) -> f64 {
        let (a0, a1, u0) = (indicator(a0), indicator(a1), f64::from(u8::from(self.u0)));
        2.5 - 0.5 * a0 - 0.75 * a1 + 0.2 * a0 * a1 - u0 + self.eps
    }
}

fn indicator(action: u32) -> f64 {
    assert!(action < 2, "Diabetes: action {action} is not 0 or 1");
    f64::from(action)
}

/// One subject going through the study's three visits.
#[derive(Debug, Clone, Default)]
pub struct Diabetes {
    subject: Subject,
    visit: u32,
    /// The previous action (0 at visit 0).
    action: u32,
    /// The last measurement: none (0) at visit 0, L1 at visit 1, Y at visit 2.
    measurement: f64,
}

impl Diabetes {
    /// Starts an episode at s0 for `subject`.
    pub fn set_subject(&mut self, subject: Subject) {
        *self = Diabetes { subject, ..Diabetes::default() };
    }

    pub fn subject(&self) -> Subject {
        self.subject
    }

    /// The behaviour policy's probability of action 1 at the current visit (0 or 1).
    pub fn behaviour_p1(&self) -> f64 {
        match self.visit {
            0 => 0.5,
            1 => {
                let (a0, l1) = (f64::from(self.action), self.measurement);
                0.4 + 0.5 * a0 - 0.3 * l1 - 0.4 * a0 * l1
            }
            _ => panic!("Diabetes: the episode has ended; no action is due"),
        }
    }

    /// An action of the behaviour policy at the current visit.
    pub fn behaviour_action(&self, rng: &mut Rng) -> u32 {
        u32::from(rng.uniform() < self.behaviour_p1())
    }
}

impl Env for Diabetes {
    const ID: &'static str = "Diabetes-Daniel2013";
    const OBS_DIM: usize = 3;
    const N_ACTIONS: u32 = 2;

    fn reset(&mut self, rng: &mut Rng) {
        self.set_subject(Subject::draw(rng));
    }

    fn step(&mut self, action: u32) -> Step {
        let step = match self.visit {
            0 => {
                self.measurement = f64::from(self.subject.l1(action));
                Step::default()
            }
            1 => {
                self.measurement = self.subject.y(self.action, action);
                Step { reward: 1.0 / self.measurement, terminated: true, truncated: false }
            }
            _ => panic!("Diabetes: step after the episode ended; reset first"),
        };
        self.visit += 1;
        self.action = action;
        step
    }

    fn observe(&self, out: &mut [f32]) {
        out.copy_from_slice(&[self.visit as f32, self.action as f32, self.measurement as f32]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One case of `tests/data/diabetes_cases.json` (see `make_env_fixtures.py`).
    #[derive(serde::Deserialize)]
    struct Case {
        u0: f64,
        u_l: f64,
        eps: f64,
        actions: [u32; 2],
        states: [[f64; 3]; 3],
        rewards: [f64; 2],
        terminated: [bool; 2],
    }

    #[test]
    fn replays_the_reference_implementation() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/diabetes_cases.json");
        let cases: Vec<Case> =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert_eq!(cases.len(), 32);
        let (mut env, mut obs) = (Diabetes::default(), [0.0f32; 3]);
        for (k, c) in cases.iter().enumerate() {
            let subject = Subject { u0: c.u0 == 1.0, u_l: c.u_l, eps: c.eps };
            env.set_subject(subject);
            env.observe(&mut obs);
            assert_eq!(obs, [0.0; 3], "case {k}: s0");
            for t in 0..2 {
                let step = env.step(c.actions[t]);
                env.observe(&mut obs);
                for (a, b) in obs.iter().zip(&c.states[t + 1]) {
                    assert!(
                        (f64::from(*a) - b).abs() <= 1e-6,
                        "case {k} s{}: {obs:?} vs {:?}",
                        t + 1,
                        c.states[t + 1]
                    );
                }
                assert!(
                    (step.reward - c.rewards[t]).abs() <= 1e-6,
                    "case {k} r{}: {}",
                    t + 1,
                    step.reward
                );
                assert_eq!((step.terminated, step.truncated), (c.terminated[t], false), "case {k}");
            }
            let [a0, a1] = c.actions;
            assert_eq!(f64::from(subject.l1(a0)), c.states[1][2]);
            assert!((subject.y(a0, a1) - c.states[2][2]).abs() <= 1e-12);
        }
    }

    #[test]
    fn counterfactual_means_match_the_model() {
        let n = 200_000;
        let mut env = Diabetes::default();
        // Sums of Y and Y² per (a0, a1), and of L1 per a0.
        let (mut y, mut y2, mut l1) = ([[0.0f64; 2]; 2], [[0.0f64; 2]; 2], [0.0f64; 2]);
        for k in 0..n {
            env.reset(&mut Rng::keyed(2013, k));
            let s = env.subject();
            for a0 in 0..2 {
                l1[a0 as usize] += f64::from(s.l1(a0));
                for a1 in 0..2 {
                    let v = s.y(a0, a1);
                    y[a0 as usize][a1 as usize] += v;
                    y2[a0 as usize][a1 as usize] += v * v;
                }
            }
        }
        let n = n as f64;
        for (a0, (l1, (y, y2))) in l1.iter().zip(y.iter().zip(&y2)).enumerate() {
            let a0f = a0 as f64;
            // E[L1(a0)] = 0.25 + 0.3·a0 − (0.2 + 0.05·a0)·P(U0 = 1).
            let (mean, want) = (l1 / n, 0.25 + 0.3 * a0f - (0.2 + 0.05 * a0f) * 0.4);
            let se = (want * (1.0 - want) / n).sqrt();
            assert!((mean - want).abs() < 4.0 * se, "E[L1({a0})] = {mean}, want {want} (se {se})");
            for a1 in 0..2 {
                let a1f = a1 as f64;
                let mean = y[a1] / n;
                let se = ((y2[a1] / n - mean * mean) / n).sqrt();
                let want = 2.1 - 0.5 * a0f - 0.75 * a1f + 0.2 * a0f * a1f;
                assert!(
                    (mean - want).abs() < 4.0 * se,
                    "E[Y({a0}, {a1})] = {mean}, want {want} (se {se})"
                );
            }
        }
    }

    #[test]
    fn behaviour_policy_follows_its_table() {
        let mut env = Diabetes::default();
        // (A0, L1) -> P(A1 = 1) = 0.4 + 0.5·A0 − 0.3·L1 − 0.4·A0·L1; u_L picks L1.
        for (a0, u_l, want) in [(0, 0.9, 0.4), (0, 0.0, 0.1), (1, 0.9, 0.9), (1, 0.0, 0.2)] {
            env.set_subject(Subject { u0: false, u_l, eps: 0.0 });
            assert_eq!(env.behaviour_p1(), 0.5);
            env.step(a0);
            assert!((env.behaviour_p1() - want).abs() < 1e-12, "A0 {a0}, u_L {u_l}");
        }
        let mut rng = Rng::keyed(4, 0);
        let ones = (0..10_000).filter(|_| env.behaviour_action(&mut rng) == 1).count();
        assert!((1_800..2_200).contains(&ones), "{ones} of 10000 at p = 0.2");
    }

    #[test]
    #[should_panic(expected = "after the episode ended")]
    fn stepping_past_the_end_is_refused() {
        let mut env = Diabetes::default();
        env.step(0);
        env.step(0);
        env.step(0);
    }
}
