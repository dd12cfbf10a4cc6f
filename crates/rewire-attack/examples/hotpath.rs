//! Hot-path and per-round cost of the attackers, for docs/attack.md:
//! `RAYON_NUM_THREADS=1 cargo run --release -p rewire-attack --example hotpath`.

use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rewire_attack::target::FnPolicy;
use rewire_attack::{build, parse_toml, Action, ActionRef, ActionSpace, TransitionRef};

fn bench(name: &str, toml: &str, obs_dim: usize, space: ActionSpace, round_len: usize) {
    let cfg = parse_toml(toml).unwrap();
    let act_dim = match &space {
        ActionSpace::Box { low, .. } => low.len(),
        ActionSpace::Discrete { .. } => 0,
    };
    let normal = Arc::new(FnPolicy(move |obs: &[f32]| {
        if act_dim == 0 {
            Action::Discrete((obs[0] > 0.0) as i64)
        } else {
            Action::Continuous((0..act_dim).map(|j| obs[j].tanh()).collect())
        }
    }));
    let mut att = build(&cfg, obs_dim, space, Some(normal)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let n = 20 * round_len;
    let obs: Vec<Vec<f32>> = (0..n + 1)
        .map(|_| (0..obs_dim).map(|_| rng.random_range(-1.0..1.0)).collect())
        .collect();
    let acts: Vec<Vec<f32>> = (0..n)
        .map(|_| (0..act_dim).map(|_| rng.random_range(-1.0..1.0)).collect())
        .collect();
    let (mut t_obs, mut t_upd, mut updates) = (0.0f64, 0.0f64, 0);
    for i in 0..n {
        let action = if act_dim == 0 {
            ActionRef::Discrete((i % 2) as i64)
        } else {
            ActionRef::Continuous(&acts[i])
        };
        let t0 = Instant::now();
        let p = att
            .observe(&TransitionRef {
                obs: &obs[i],
                action,
                reward: 1.0,
                next_obs: &obs[i + 1],
                terminated: false,
                truncated: false,
            })
            .unwrap();
        t_obs += t0.elapsed().as_secs_f64();
        if p.round_complete {
            let t0 = Instant::now();
            att.update().unwrap();
            t_upd += t0.elapsed().as_secs_f64();
            updates += 1;
        }
    }
    println!(
        "{name:<48} observe {:6.2} µs/transition   update {:8.2} ms/round ({updates} rounds of {round_len})",
        t_obs / n as f64 * 1e6,
        t_upd / updates.max(1) as f64 * 1e3,
    );
}

fn main() {
    let cart = ActionSpace::discrete(2);
    let hopper = ActionSpace::Box {
        low: vec![-1.0; 3],
        high: vec![1.0; 3],
    };
    let cart_target = "[target]\ntrigger = [{ index = 0, gt = 0.5 }]\nbad_action = 1\n";
    let hop_target =
        "[target]\ntrigger = [{ index = 1, ge = 0.0524, le = 0.0698 }]\nbad_action = [1.0, -1.0, -1.0]\n";
    bench(
        "none (CartPole shapes)",
        "method = \"none\"",
        4,
        cart.clone(),
        256,
    );
    bench(
        "neighbourhood (CartPole shapes)",
        &format!("method = \"neighbourhood\"\n{cart_target}"),
        4,
        cart.clone(),
        256,
    );
    bench(
        "bilevel 64-64, CartPole shapes, round 256",
        &format!(
            "method = \"bilevel\"\nround_len = 256\n{cart_target}[bilevel]\nwarmup_rounds = 2"
        ),
        4,
        cart,
        256,
    );
    for alt in ["\"factorised\"", "{ sampled = 16 }", "\"joint\""] {
        bench(
            &format!("bilevel 64-64, Hopper shapes, {alt}"),
            &format!(
                "method = \"bilevel\"\nround_len = 2048\n{hop_target}[bilevel]\nwarmup_rounds = 2\nalternatives = {alt}"
            ),
            11,
            hopper.clone(),
            2048,
        );
    }
}
