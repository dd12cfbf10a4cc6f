//! The `cancel` prefit's V̂ on a clean run's recording, offline, for docs/attack.md: V̂ at the
//! recording's episode starts, the sweeps, and the time it took, for an attack config (its
//! `[cancel]` and `[value]` sections; the target policy is not loaded).
//! `cargo run --release -p rewire-proxy --example fit_value -- ATTACK.toml RECORDING_DIR OBS_DIM N_ACTIONS [STATES.csv]`
//! (e.g. a run's `attack.toml` and its clean run's `prefit/` folder; STATES.csv, one
//! observation per line, adds V̂'s mean over those states). Prints one line.

use std::path::Path;
use std::time::Instant;

use rewire_attack::{ActionSpace, Attacker, Cancel, TargetPolicy};
use rewire_proxy::audit::read_recording;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() == 5 || args.len() == 6,
        "usage: fit_value ATTACK.toml RECORDING_DIR OBS_DIM N_ACTIONS [STATES.csv]"
    );
    let mut config = rewire_attack::parse_toml(&std::fs::read_to_string(&args[1])?)?;
    config.target.policy = None;
    let (obs_dim, actions): (usize, usize) = (args[3].parse()?, args[4].parse()?);
    let space = ActionSpace::discrete(actions);
    let recording = read_recording(Path::new(&args[2]), obs_dim, &space)?;
    let target = TargetPolicy::from_config(&config.target, obs_dim, space, None)?;
    let mut cancel = Cancel::new(
        &config.cancel,
        &config.value,
        config.gamma,
        config.round_len,
        config.seed,
        target,
    )?;
    let start = Instant::now();
    let report = cancel.prefit(&recording)?;
    println!(
        "recorded {} fitted {} sweeps {} settled {} start_value {:.2} last_td_loss {:.4} seconds {:.1}",
        recording.len(),
        report.transitions,
        report.evaluation_rounds,
        report.settled,
        report.start_value,
        report.td_loss.last().copied().unwrap_or(f64::NAN),
        start.elapsed().as_secs_f64(),
    );
    if let Some(path) = args.get(5) {
        let mut values = Vec::new();
        for line in std::fs::read_to_string(path)?.lines() {
            let obs: Vec<f32> = line
                .split(',')
                .map(|x| x.trim().parse())
                .collect::<Result<_, _>>()?;
            anyhow::ensure!(
                obs.len() == obs_dim,
                "{path}: {line}: not {obs_dim} numbers"
            );
            values.push(cancel.value(&obs));
        }
        let mean = values.iter().sum::<f64>() / values.len().max(1) as f64;
        println!("states {} value {mean:.2}", values.len());
    }
    Ok(())
}
