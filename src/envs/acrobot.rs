//! Gymnasium's `Acrobot-v1`, ported faithfully: the same "book" dynamics (Sutton and Barto,
//! 2018; Sutton, 1996), integrated by the same single fourth-order Runge-Kutta step over
//! dt = 0.2 s with the same operations in the same order, in f64 as Gymnasium computes it, so
//! trajectories agree with Gymnasium's to the last bit wherever the platform's `sin` and `cos`
//! agree with NumPy's (the tests replay episodes recorded with Gymnasium 1.4 and allow 1e-6).
//! One exception: Gymnasium draws the initial state in float32 and takes its first observation's
//! `cos` and `sin` in float32, this port in f64 then rounded, which differs by one float32 ulp
//! in about one reset in a thousand.
//! Source: `gymnasium/envs/classic_control/acrobot.py`, with the 500-step `TimeLimit` of the
//! `Acrobot-v1` registration.
//!
//! [`Acrobot`] is one environment, [`AcrobotVec`] many. The state is [θ1, θ2, θ̇1, θ̇2]
//! (θ1 from straight down, θ2 relative to the first link); the observation is
//! [cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2] in f32; actions 0, 1, 2 apply torque −1, 0, +1.
//!
//! ```
//! use ctdg_infer::envs::{Acrobot, Env};
//!
//! let mut env = Acrobot::default();
//! env.set_state([std::f64::consts::PI - 0.3, 0.2, 1.0, -0.5]); // nearly upright
//! let step = env.step(2);
//! assert!(step.terminated && step.reward == 0.0);
//! let mut obs = [0.0; 6];
//! env.observe(&mut obs);
//! ```
use std::f64::consts::PI;

use super::{Env, EnvVec, Rng, Step};

/// Many Acrobots, for [`VecEnv`](super::VecEnv).
pub type AcrobotVec = EnvVec<Acrobot>;

/// One Acrobot and its `TimeLimit` step count.
#[derive(Debug, Clone, Default)]
pub struct Acrobot {
    state: [f64; 4],
    steps: u32,
}

/// Gymnasium's `AcrobotEnv` constants.
const DT: f64 = 0.2;
const LINK_LENGTH_1: f64 = 1.0;
const LINK_MASS_1: f64 = 1.0;
const LINK_MASS_2: f64 = 1.0;
const LINK_COM_POS_1: f64 = 0.5;
const LINK_COM_POS_2: f64 = 0.5;
const LINK_MOI: f64 = 1.0;
const MAX_VEL_1: f64 = 4.0 * PI;
const MAX_VEL_2: f64 = 9.0 * PI;
const AVAIL_TORQUE: [f64; 3] = [-1.0, 0.0, 1.0];

impl Acrobot {
    /// `max_episode_steps` of the `Acrobot-v1` registration.
    pub const MAX_STEPS: u32 = 500;

    /// Starts an episode from `state` ([θ1, θ2, θ̇1, θ̇2]), as setting `env.unwrapped.state`
    /// right after a reset does in Gymnasium.
    pub fn set_state(&mut self, state: [f64; 4]) {
        self.state = state;
        self.steps = 0;
    }

    /// [θ1, θ2, θ̇1, θ̇2].
    pub fn state(&self) -> [f64; 4] {
        self.state
    }
}

impl Env for Acrobot {
    const ID: &'static str = "Acrobot-v1";
    const OBS_DIM: usize = 6;
    const N_ACTIONS: u32 = 3;

    /// Each state variable Uniform(−0.1, 0.1), rounded to f32 as Gymnasium's reset does
    /// (`.astype(np.float32)`); the draws are this crate's, not NumPy's.
    fn reset(&mut self, rng: &mut Rng) {
        let state = std::array::from_fn(|_| (-0.1 + 0.2 * rng.uniform()) as f32 as f64);
        self.set_state(state);
    }

    /// `AcrobotEnv.step` (with `torque_noise_max` 0) under `TimeLimit`.
    fn step(&mut self, action: u32) -> Step {
        assert!(action < Self::N_ACTIONS, "Acrobot: action {action} is not 0, 1 or 2");
        let mut ns = rk4(self.state, AVAIL_TORQUE[action as usize]);
        ns[0] = wrap(ns[0], -PI, PI);
        ns[1] = wrap(ns[1], -PI, PI);
        ns[2] = ns[2].clamp(-MAX_VEL_1, MAX_VEL_1);
        ns[3] = ns[3].clamp(-MAX_VEL_2, MAX_VEL_2);
        self.state = ns;
        self.steps += 1;
        let terminated = -ns[0].cos() - (ns[1] + ns[0]).cos() > 1.0;
        Step {
            reward: if terminated { 0.0 } else { -1.0 },
            terminated,
            truncated: self.steps >= Self::MAX_STEPS,
        }
    }

    /// `AcrobotEnv._get_ob`.
    fn observe(&self, out: &mut [f32]) {
        let [t1, t2, w1, w2] = self.state;
        out.copy_from_slice(&[t1.cos(), t1.sin(), t2.cos(), t2.sin(), w1, w2].map(|x| x as f32));
    }
}

/// Gymnasium's `rk4` over t = [0, dt]: one classical Runge-Kutta step of `dsdt`. Gymnasium
/// integrates [s, torque] with the torque's derivative 0, so the torque stays a constant here.
fn rk4(y0: [f64; 4], torque: f64) -> [f64; 4] {
    let dt2 = DT / 2.0;
    let at = |k: [f64; 4], h: f64| std::array::from_fn(|j| y0[j] + h * k[j]);
    let k1 = dsdt(y0, torque);
    let k2 = dsdt(at(k1, dt2), torque);
    let k3 = dsdt(at(k2, dt2), torque);
    let k4 = dsdt(at(k3, DT), torque);
    // NumPy's order: y0 + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4).
    std::array::from_fn(|j| y0[j] + DT / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]))
}

/// `AcrobotEnv._dsdt` with `book_or_nips = "book"`: the equations of motion of Sutton and
/// Barto's book, each expression as Gymnasium writes it (floating-point order matters).
fn dsdt(s: [f64; 4], a: f64) -> [f64; 4] {
    let (m1, m2, l1) = (LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1);
    let (lc1, lc2, i1, i2) = (LINK_COM_POS_1, LINK_COM_POS_2, LINK_MOI, LINK_MOI);
    let g = 9.8;
    let [theta1, theta2, dtheta1, dtheta2] = s;
    let d1 =
        m1 * (lc1 * lc1) + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * theta2.cos()) + i1 + i2;
    let d2 = m2 * (lc2 * lc2 + l1 * lc2 * theta2.cos()) + i2;
    let phi2 = m2 * lc2 * g * (theta1 + theta2 - PI / 2.0).cos();
    let phi1 = -m2 * l1 * lc2 * pow2(dtheta2) * theta2.sin()
        - 2.0 * m2 * l1 * lc2 * dtheta2 * dtheta1 * theta2.sin()
        + (m1 * lc1 + m2 * l1) * g * (theta1 - PI / 2.0).cos()
        + phi2;
    let ddtheta2 = (a + d2 / d1 * phi1 - m2 * l1 * lc2 * pow2(dtheta1) * theta2.sin() - phi2)
        / (m2 * (lc2 * lc2) + i2 - pow2(d2) / d1);
    let ddtheta1 = -(d2 * ddtheta2 + phi1) / d1;
    [dtheta1, dtheta2, ddtheta1, ddtheta2]
}

/// `x**2` of a NumPy float64 scalar, as `_dsdt` squares its variables: libm's `pow(x, 2.0)`,
/// which glibc rounds to within 0.52 ulp and so not always to the correctly rounded `x * x`
/// (and one ulp is enough to part chaotic trajectories). The constant
/// squares (`lc1**2`, ...) are exact either way. The exponent goes through `black_box` because
/// LLVM rewrites `pow(x, 2.0)` into `x * x`.
fn pow2(x: f64) -> f64 {
    x.powf(std::hint::black_box(2.0))
}

/// Gymnasium's `wrap`: shifts `x` by whole periods into [m, M].
fn wrap(mut x: f64, m: f64, big_m: f64) -> f64 {
    let diff = big_m - m;
    while x > big_m {
        x -= diff;
    }
    while x < m {
        x += diff;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One episode of `tests/data/acrobot_trajectories.json` (see `make_env_fixtures.py`).
    #[derive(serde::Deserialize)]
    struct Episode {
        name: String,
        initial_state: [f64; 4],
        /// The same exactly: serde_json may read a 17-digit float one ulp off, and a chaotic
        /// system grows that past the tolerance.
        initial_state_bits: [u64; 4],
        actions: Vec<u32>,
        states: Vec<[f64; 4]>,
        observations: Vec<[f32; 6]>,
        rewards: Vec<f64>,
        terminated: Vec<bool>,
        truncated: Vec<bool>,
    }

    #[test]
    fn replays_gymnasium_episodes() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/acrobot_trajectories.json");
        let episodes: Vec<Episode> =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert!(episodes.len() >= 20);
        let (mut env, mut obs) = (Acrobot::default(), [0.0f32; 6]);
        let (mut terminated, mut truncated) = (0, 0);
        for e in &episodes {
            let initial = e.initial_state_bits.map(f64::from_bits);
            assert!(
                initial.iter().zip(&e.initial_state).all(|(a, b)| (a - b).abs() <= 1e-12),
                "{}",
                e.name
            );
            env.set_state(initial);
            for (t, &action) in e.actions.iter().enumerate() {
                let step = env.step(action);
                let at = format!("{} step {t}", e.name);
                let state_error = env
                    .state()
                    .iter()
                    .zip(&e.states[t])
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                assert!(
                    state_error <= 1e-6,
                    "{at}: state {:?}, Gymnasium {:?}",
                    env.state(),
                    e.states[t]
                );
                env.observe(&mut obs);
                let obs_error = obs
                    .iter()
                    .zip(&e.observations[t])
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(
                    obs_error <= 1e-6,
                    "{at}: observation {obs:?}, Gymnasium {:?}",
                    e.observations[t]
                );
                let want = Step {
                    reward: e.rewards[t],
                    terminated: e.terminated[t],
                    truncated: e.truncated[t],
                };
                assert_eq!(step, want, "{at}");
            }
            terminated += usize::from(*e.terminated.last().unwrap());
            truncated += usize::from(*e.truncated.last().unwrap());
        }
        assert!(
            terminated > 0 && truncated > 0,
            "the fixture lacks terminated or truncated episodes"
        );
    }

    #[test]
    fn resets_are_small_f32_states_and_truncate_after_500_steps() {
        let mut env = Acrobot::default();
        env.reset(&mut Rng::keyed(0, 0));
        for x in env.state() {
            assert!(x.abs() <= 0.1 && x == x as f32 as f64, "{x}");
        }
        // Hanging still with no torque never reaches the goal.
        env.set_state([0.0; 4]);
        for t in 1..=Acrobot::MAX_STEPS {
            let step = env.step(1);
            assert_eq!(
                (step.reward, step.terminated, step.truncated),
                (-1.0, false, t == Acrobot::MAX_STEPS)
            );
        }
        env.set_state([0.0; 4]);
        assert!(!env.step(1).truncated, "set_state restarts the step count");
    }

    #[test]
    fn wrap_shifts_by_whole_periods() {
        assert_eq!(wrap(3.0 * PI / 2.0, -PI, PI), 3.0 * PI / 2.0 - 2.0 * PI);
        assert_eq!(wrap(-10.0, -PI, PI), -10.0 + 2.0 * PI + 2.0 * PI);
        assert_eq!(wrap(PI, -PI, PI), PI);
    }
}
