//! A controller: a fixed-rate loop that reads a sensor frame, keeps the frame stack, asks the
//! shipped Acrobot policy (a dueling Q-network trained by CQL) for an action and applies it. The
//! native Acrobot stands in for the robot; the loop runs at 200 Hz for 2 000 ticks and prints
//! the episodes it ran and the percentiles of the decisions' latency.
//!
//! ```sh
//! cargo run --release --example controller [-- ACROBOT_POLICY.onnx]
//! ```
//! Expected output: 23 episodes on every machine; the latencies and missed deadlines are the
//! machine's (each decision starts on a thread woken from sleep, with cold caches, so it takes
//! several times `cargo bench --bench policy`; benches/RESULTS.md, "Policies"):
//! ```text
//! 2000 ticks at 200 Hz, 23 episodes; act() latency p50 P µs, p99 Q µs, max M µs; N deadlines missed
//! ```
use std::time::{Duration, Instant};

use ctdg_infer::{
    envs::{Acrobot, Env, Rng},
    policy::{Action, Policy},
};

fn main() -> Result<(), ctdg_infer::Error> {
    let path = std::env::args().nth(1).unwrap_or_else(|| "models/acrobot/cql.onnx".into());
    // Load once: a dense chain, run by the crate's own allocation-free engine (pure Rust).
    let mut policy = Policy::load(path.as_ref())?;
    let mut frames = policy.frame_stack(); // state [N_S, D] = [2, 6]
    let (mut robot, mut rng) = (Acrobot::default(), Rng::keyed(0, 0));
    let mut frame = [0.0f32; 6]; // one sensor frame [D]

    // Start an episode: the first frame fills the whole stack.
    robot.reset(&mut rng);
    robot.observe(&mut frame);
    frames.reset(&frame);

    let period = Duration::from_millis(5); // 200 Hz
    let (ticks, mut episodes, mut missed) = (2000, 1, 0);
    let mut latencies = Vec::with_capacity(ticks);
    let mut deadline = Instant::now() + period;
    for _ in 0..ticks {
        // Decide: the state [N_S, D] in, one of the 3 discrete actions out, timed.
        let started = Instant::now();
        let action = match policy.act(frames.state())? {
            Action::Discrete(a) => a,
            Action::Box(_) => unreachable!("Acrobot's policy is discrete"),
        };
        latencies.push(started.elapsed());

        // Act, then read the next frame (a new episode when this one ends).
        if robot.step(action).done() {
            robot.reset(&mut rng);
            robot.observe(&mut frame);
            frames.reset(&frame);
            episodes += 1;
        } else {
            robot.observe(&mut frame);
            frames.push(&frame);
        }

        // Hold the rate: sleep to the next tick, count the ticks already late.
        let now = Instant::now();
        if now > deadline {
            missed += 1;
        } else {
            std::thread::sleep(deadline - now);
        }
        deadline += period;
    }

    latencies.sort();
    let at = |q: f64| latencies[((latencies.len() - 1) as f64 * q) as usize].as_secs_f64() * 1e6;
    println!(
        "{ticks} ticks at 200 Hz, {episodes} episodes; act() latency p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs; {missed} deadlines missed",
        at(0.5),
        at(0.99),
        at(1.0)
    );
    Ok(())
}
