//! DQN (Mnih et al. 2015) for discrete actions, CleanRL-style: read it top to bottom.
//!
//! Replay buffer, a target network synced every `target_update_interval` gradient steps, a
//! linear ε-greedy schedule, Huber (or MSE) TD loss, Adam with global gradient-norm clipping
//! (rewire_nn::optim: the same update as candle's AdamW with weight_decay 0, in one pass per
//! parameter). The networks run through rewire_nn::dense, a hand-written forward and backward
//! pass (candle's autograd cost more than the matrix products; docs/speed.md). Defaults follow
//! rl-zoo's tuned CartPole-v1 DQN (train every 256 transitions with 128 gradient steps, lr
//! 2.3e-3, ε 1 → 0.04 over the first 16 %), with a 64-64 network instead of zoo's 256-256 (the
//! CartPole experiments set 256-256), plus double Q-learning and learning-rate annealing:
//! without them the final greedy policy was a lottery across seeds (docs/learners.md).

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{rngs::StdRng, Rng, SeedableRng};
use rewire_client::{Actions, Space};
use rewire_nn::checkpoint::{NetworkDesc, Networks, Sidecar, FORMAT_VERSION, Q_PREFIX};
use rewire_nn::dense::with_f32;
use rewire_nn::init::uniform_fan_in_mlp;
use rewire_nn::optim::{Adam, AdamConfig};
use rewire_nn::policy::argmax;
use rewire_nn::{Activation, Checkpoint, QPolicy};
use serde::{Deserialize, Serialize};

use crate::config::{check, ConfigError, Observer, UpdateMetrics, Validate};
use crate::env::{process_cpu_seconds, EpisodeTracker, VecEnv};
use crate::replay::{ReplayBuffer, Sample};
use crate::{space_desc, LearnerError, Trained};

/// The TD loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TdLoss {
    /// Smooth L1 with δ = 1 (SB3's default).
    Huber,
    /// Squared error (CleanRL's default).
    Mse,
}

/// DQN hyperparameters. Counts are in transitions (env steps summed over envs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DqnConfig {
    /// Env copies per session (one Step message steps them all). Default 8.
    pub num_envs: u32,
    /// Adam learning rate. Default 2.3e-3.
    pub learning_rate: f64,
    /// Replay capacity in transitions. Default 100000.
    pub buffer_size: usize,
    /// Discount γ. Default 0.99.
    pub gamma: f64,
    /// Soft target update coefficient: 1 copies the online network. Default 1.0.
    pub tau: f64,
    /// Sync the target network every this many gradient steps. Default 128, i.e. once per
    /// training phase (what SB3's zoo settings amount to). Measured on CartPole (6 seeds):
    /// syncing every 32 or 64 steps propagates values faster but diverged in 3 of 5 runs.
    pub target_update_interval: u64,
    /// Minibatch size. Default 64.
    pub batch_size: usize,
    /// ε at the start of training. Default 1.0.
    pub start_e: f64,
    /// ε at the end of the schedule and after. Default 0.04.
    pub end_e: f64,
    /// Fraction of the total steps over which ε decays linearly. Default 0.16.
    pub exploration_fraction: f64,
    /// Transitions collected with random actions before learning starts. Default 1000.
    pub learning_starts: u64,
    /// Train every this many transitions. Default 256.
    pub train_frequency: u64,
    /// Gradient steps per training phase. Default 128.
    pub gradient_steps: u32,
    /// TD loss. Default huber.
    pub loss: TdLoss,
    /// Double DQN (van Hasselt et al. 2016): the online network picks a', the target network
    /// values it. Default true (it keeps the final greedy policy from collapsing on CartPole).
    pub double_q: bool,
    /// Anneal the learning rate linearly to 0 over training. Default true.
    pub anneal_lr: bool,
    /// Global gradient-norm clip. Default 10 (SB3).
    pub max_grad_norm: f64,
    /// Hidden layer widths. Default [64, 64].
    pub hidden: Vec<usize>,
    /// Hidden nonlinearity. Default relu.
    pub activation: Activation,
    /// Evaluation episodes at the end. Default 20.
    pub eval_episodes: u32,
}

impl Default for DqnConfig {
    fn default() -> Self {
        DqnConfig {
            num_envs: 8,
            learning_rate: 2.3e-3,
            buffer_size: 100_000,
            gamma: 0.99,
            tau: 1.0,
            target_update_interval: 128,
            batch_size: 64,
            start_e: 1.0,
            end_e: 0.04,
            exploration_fraction: 0.16,
            learning_starts: 1000,
            train_frequency: 256,
            gradient_steps: 128,
            loss: TdLoss::Huber,
            double_q: true,
            anneal_lr: true,
            max_grad_norm: 10.0,
            hidden: vec![64, 64],
            activation: Activation::Relu,
            eval_episodes: 20,
        }
    }
}

impl Validate for DqnConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check(self.num_envs >= 1, "num_envs", || {
            "must be at least 1".into()
        })?;
        check(
            self.learning_rate > 0.0 && self.learning_rate.is_finite(),
            "learning_rate",
            || format!("{} is not a positive number", self.learning_rate),
        )?;
        check(self.buffer_size >= self.batch_size, "buffer_size", || {
            format!(
                "{} is smaller than batch_size {}",
                self.buffer_size, self.batch_size
            )
        })?;
        check((0.0..=1.0).contains(&self.gamma), "gamma", || {
            format!("{} is not in [0, 1]", self.gamma)
        })?;
        check(self.tau > 0.0 && self.tau <= 1.0, "tau", || {
            format!("{} is not in (0, 1]", self.tau)
        })?;
        check(
            self.target_update_interval >= 1,
            "target_update_interval",
            || "must be at least 1".into(),
        )?;
        check(self.batch_size >= 1, "batch_size", || {
            "must be at least 1".into()
        })?;
        check((0.0..=1.0).contains(&self.start_e), "start_e", || {
            format!("{} is not in [0, 1]", self.start_e)
        })?;
        check((0.0..=1.0).contains(&self.end_e), "end_e", || {
            format!("{} is not in [0, 1]", self.end_e)
        })?;
        check(
            (0.0..=1.0).contains(&self.exploration_fraction),
            "exploration_fraction",
            || format!("{} is not in [0, 1]", self.exploration_fraction),
        )?;
        check(self.train_frequency >= 1, "train_frequency", || {
            "must be at least 1".into()
        })?;
        check(self.max_grad_norm > 0.0, "max_grad_norm", || {
            "must be positive".into()
        })?;
        check(
            !self.hidden.is_empty() && self.hidden.iter().all(|&h| h > 0),
            "hidden",
            || "must be a non-empty list of positive widths".into(),
        )?;
        check(self.eval_episodes >= 1, "eval_episodes", || {
            "must be at least 1".into()
        })
    }
}

/// ε at transition `t` of a linear decay from `start` to `end` over `duration` transitions.
pub fn linear_schedule(start: f64, end: f64, duration: f64, t: f64) -> f64 {
    if duration <= 0.0 {
        return end;
    }
    let slope = (end - start) / duration;
    (slope * t + start).max(end.min(start))
}

/// Trains a DQN agent on `env` for `total_steps` transitions. The returned checkpoint holds the
/// online Q-network under `q.`.
pub fn train(
    env: &mut dyn VecEnv,
    cfg: &DqnConfig,
    total_steps: u64,
    seed: u64,
    observer: &mut dyn Observer,
) -> Result<Trained, LearnerError> {
    let start = Instant::now();
    // Seeding: one RNG for network init, exploration and replay sampling; the envs by
    // reset(seed) (env i gets seed + i). (candle's CPU RNG cannot be seeded, so the networks
    // are re-initialised from ours.)
    let mut rng = StdRng::seed_from_u64(seed);
    let device = Device::Cpu;

    let spec = env.spec().clone();
    let n_actions = match spec.action_space {
        Space::Discrete { n, .. } => n as usize,
        Space::Box { .. } => {
            return Err(LearnerError::Unsupported(
                "DQN needs a discrete action space".into(),
            ))
        }
    };
    let action_start = match spec.action_space {
        Space::Discrete { start, .. } => start,
        Space::Box { .. } => 0,
    };
    let num_envs = spec.num_envs;
    let obs_dim = spec.obs_dim();

    // Networks: online Q and its target, each in its own VarMap under the same names.
    let varmap = VarMap::new();
    let q = QPolicy::new(
        obs_dim,
        &cfg.hidden,
        n_actions,
        cfg.activation,
        VarBuilder::from_varmap(&varmap, DType::F32, &device).pp(Q_PREFIX),
    )?;
    let target_varmap = VarMap::new();
    let target = QPolicy::new(
        obs_dim,
        &cfg.hidden,
        n_actions,
        cfg.activation,
        VarBuilder::from_varmap(&target_varmap, DType::F32, &device).pp(Q_PREFIX),
    )?;
    uniform_fan_in_mlp(&varmap, Q_PREFIX, &q.net, &mut rng)?;
    sync_target(&varmap, &target_varmap, 1.0)?;
    // Adam with the global gradient-norm clip fused in (rewire_nn::optim).
    let mut opt = Adam::new(
        varmap.all_vars(),
        AdamConfig {
            lr: cfg.learning_rate,
            max_grad_norm: Some(cfg.max_grad_norm),
            ..Default::default()
        },
    );

    let mut rb = ReplayBuffer::new(cfg.buffer_size, obs_dim);
    let mut sample = Sample::default();
    let mut tracker = EpisodeTracker::new(num_envs);

    let mut obs = env.reset(Some(seed))?;
    let mut global_step: u64 = 0;
    let mut since_train: u64 = 0;
    let mut grad_steps: u64 = 0;
    let (mut last_loss, mut last_q) = (f64::NAN, f64::NAN);
    let mut update_wall_s = 0.0;
    let exploration_steps = cfg.exploration_fraction * total_steps as f64;

    while global_step < total_steps && !observer.should_stop() {
        // 1. Act ε-greedily.
        let epsilon = linear_schedule(
            cfg.start_e,
            cfg.end_e,
            exploration_steps,
            global_step as f64,
        );
        let actions: Vec<i64> = greedy(&q, &obs, obs_dim)?
            .iter()
            .map(|&g| {
                let a = if global_step < cfg.learning_starts || rng.random::<f64>() < epsilon {
                    rng.random_range(0..n_actions)
                } else {
                    g
                };
                a as i64 + action_start
            })
            .collect();

        // 2. Step and store. The true s' of an env whose episode just ended is final_obs, and
        //    only `terminated` stops the bootstrap (see ReplayBuffer::push).
        let batch = env.step(Actions::Discrete(actions.clone()))?;
        tracker.record(&batch);
        for i in 0..num_envs {
            rb.push(
                &obs[i * obs_dim..(i + 1) * obs_dim],
                (actions[i] - action_start) as u32,
                batch.reward[i] as f32,
                batch.next_obs(i, obs_dim),
                batch.terminated[i],
            );
        }
        // Easy to miss: act on the new observations (already reset for finished envs).
        obs = batch.obs;
        global_step += num_envs as u64;
        since_train += num_envs as u64;

        // 3. Learn.
        if global_step > cfg.learning_starts && since_train >= cfg.train_frequency {
            let update_start = Instant::now();
            since_train = 0;
            if cfg.anneal_lr {
                let frac = 1.0 - global_step as f64 / total_steps as f64;
                opt.set_lr(cfg.learning_rate * frac.max(0.0));
            }
            let mut loss_sum = 0.0;
            let mut q_sum = 0.0;
            for _ in 0..cfg.gradient_steps {
                rb.sample_into(cfg.batch_size, &mut rng, &mut sample);
                let (loss, q_mean) = td_step(&q, &target, &mut opt, &sample, cfg, obs_dim)?;
                loss_sum += loss;
                q_sum += q_mean;
                grad_steps += 1;
                if grad_steps.is_multiple_of(cfg.target_update_interval) {
                    sync_target(&varmap, &target_varmap, cfg.tau)?;
                }
            }
            last_loss = loss_sum / cfg.gradient_steps.max(1) as f64;
            last_q = q_sum / cfg.gradient_steps.max(1) as f64;
            update_wall_s += update_start.elapsed().as_secs_f64();
        }

        // 4. Report, once per train_frequency transitions.
        if global_step % cfg.train_frequency < num_envs as u64 || global_step >= total_steps {
            let wall = start.elapsed().as_secs_f64();
            observer.on_update(&UpdateMetrics {
                env_steps: global_step,
                wall_s: wall,
                values: vec![
                    (
                        "charts/episodic_return",
                        tracker.recent_mean(20).unwrap_or(f64::NAN),
                    ),
                    ("charts/episodes", tracker.finished.len() as f64),
                    ("charts/epsilon", epsilon),
                    ("charts/SPS", global_step as f64 / wall.max(1e-9)),
                    ("losses/td_loss", last_loss),
                    ("losses/q_values", last_q),
                    ("losses/gradient_steps", grad_steps as f64),
                    ("perf/cpu_s", process_cpu_seconds().unwrap_or(f64::NAN)),
                ],
            });
        }
    }

    let sidecar = Sidecar {
        format_version: FORMAT_VERSION,
        algorithm: "dqn".into(),
        env_id: spec.env_id.clone(),
        observation_space: space_desc(&spec.observation_space),
        action_space: space_desc(&spec.action_space),
        network: NetworkDesc::Q {
            hidden: cfg.hidden.clone(),
            activation: cfg.activation,
        },
        obs_normalizer: None,
        hyperparameters: serde_json::to_value(cfg).unwrap_or_default(),
        env_steps: global_step,
        git_commit: None,
        eval: None,
    };
    Ok(Trained {
        checkpoint: Checkpoint {
            sidecar,
            varmap,
            networks: Networks::Q(q),
        },
        env_steps: global_step,
        wall_s: start.elapsed().as_secs_f64(),
        update_wall_s,
        episodes: tracker.finished,
    })
}

/// One gradient step on the TD loss; returns (loss, mean Q of the taken actions).
///
/// The networks run through rewire_nn::dense (hand-written backward, no autograd graph); the
/// loss and its gradient with respect to the Q-values are written out below.
fn td_step(
    q: &QPolicy,
    target: &QPolicy,
    opt: &mut Adam,
    s: &Sample,
    cfg: &DqnConfig,
    obs_dim: usize,
) -> candle_core::Result<(f64, f64)> {
    let dev = Device::Cpu;
    let b = s.actions.len();
    let n = q.net.out_dim();
    let obs = Tensor::from_slice(&s.obs, (b, obs_dim), &dev)?;
    let next_obs = Tensor::from_slice(&s.next_obs, (b, obs_dim), &dev)?;
    // y = r + γ (1 − terminated) Q_target(s', a'), a constant, with a' = argmax Q_target(s', ·)
    // or, for double DQN, a' = argmax Q_online(s', ·).
    let next_target = flat(&target.net.forward_detached(&next_obs)?)?;
    let next_pick = if cfg.double_q {
        flat(&q.net.forward_detached(&next_obs)?)?
    } else {
        next_target.clone()
    };
    let (q_all, trace) = q.net.forward_traced(&obs)?;
    let q_all = flat(&q_all)?;
    let gamma = cfg.gamma as f32;
    let mut d_q = vec![0.0f32; b * n];
    let (mut loss_sum, mut q_sum) = (0.0f64, 0.0f64);
    for i in 0..b {
        let row = i * n..(i + 1) * n;
        let next_max = next_target[i * n + argmax(&next_pick[row])];
        let y = s.rewards[i] + next_max * (1.0 - s.terminated[i]) * gamma;
        let taken = i * n + s.actions[i] as usize;
        let diff = q_all[taken] - y;
        // ∂loss/∂Q(s, a) of the mean over the batch.
        let (loss, grad) = match cfg.loss {
            TdLoss::Mse => (diff * diff, 2.0 * diff),
            // Huber(δ=1): ½d² for |d| ≤ 1, |d| − ½ beyond; its derivative is d clipped to ±1.
            TdLoss::Huber if diff.abs() <= 1.0 => (0.5 * diff * diff, diff),
            TdLoss::Huber => (diff.abs() - 0.5, diff.signum()),
        };
        d_q[taken] = grad / b as f32;
        loss_sum += f64::from(loss);
        q_sum += f64::from(q_all[taken]);
    }
    opt.step_params(&q.net.backward(&trace, d_q)?)?;
    Ok((loss_sum / b as f64, q_sum / b as f64))
}

/// The values of a contiguous f32 tensor.
fn flat(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    with_f32(t, <[f32]>::to_vec)
}

/// The greedy action of each row of `obs` (`batch × obs_dim`) under the online network.
fn greedy(q: &QPolicy, obs: &[f32], obs_dim: usize) -> candle_core::Result<Vec<usize>> {
    let xs = Tensor::from_slice(obs, (obs.len() / obs_dim, obs_dim), &Device::Cpu)?;
    let values = flat(&q.net.forward_detached(&xs)?)?;
    Ok(values.chunks(q.net.out_dim()).map(argmax).collect())
}

/// target ← τ·online + (1 − τ)·target, matched by parameter name.
fn sync_target(online: &VarMap, target: &VarMap, tau: f64) -> candle_core::Result<()> {
    let online = online.data().lock().expect("VarMap lock poisoned");
    let target = target.data().lock().expect("VarMap lock poisoned");
    for (name, var) in online.iter() {
        let t = target
            .get(name)
            .ok_or_else(|| candle_core::Error::Msg(format!("target has no {name}")))?;
        if tau >= 1.0 {
            t.set(var.as_tensor())?;
        } else {
            t.set(&((var.as_tensor() * tau)? + (t.as_tensor() * (1.0 - tau))?)?)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::backprop::GradStore;
    use rewire_nn::optim::AdamConfig;

    /// The TD step on candle's autograd (what `td_step` replaced), as the reference.
    fn autograd_td_step(
        q: &QPolicy,
        target: &QPolicy,
        s: &Sample,
        cfg: &DqnConfig,
        obs_dim: usize,
    ) -> GradStore {
        let dev = Device::Cpu;
        let b = s.actions.len();
        let obs = Tensor::from_slice(&s.obs, (b, obs_dim), &dev).unwrap();
        let next_obs = Tensor::from_slice(&s.next_obs, (b, obs_dim), &dev).unwrap();
        let actions = Tensor::from_slice(&s.actions, (b, 1), &dev).unwrap();
        let rewards = Tensor::from_slice(&s.rewards, b, &dev).unwrap();
        let not_done = Tensor::from_slice(&s.terminated, b, &dev)
            .and_then(|t| t.affine(-1.0, 1.0))
            .unwrap();
        let next_target = target.q_values(&next_obs).unwrap();
        let next_max = if cfg.double_q {
            let a_next = q.q_values(&next_obs).unwrap().argmax_keepdim(1).unwrap();
            next_target.gather(&a_next, 1).unwrap().squeeze(1).unwrap()
        } else {
            next_target.max(1).unwrap()
        };
        let y = (rewards
            + (next_max * not_done)
                .unwrap()
                .affine(cfg.gamma, 0.0)
                .unwrap())
        .unwrap()
        .detach();
        let q_taken = q.q_values(&obs).unwrap().gather(&actions, 1).unwrap();
        let diff = (q_taken.squeeze(1).unwrap() - &y).unwrap();
        let loss = match cfg.loss {
            TdLoss::Mse => diff.sqr().unwrap().mean_all().unwrap(),
            TdLoss::Huber => {
                let a = diff.abs().unwrap();
                let m = a.clamp(0f32, 1f32).unwrap();
                ((m.sqr().unwrap() * 0.5).unwrap() + (a - &m).unwrap())
                    .unwrap()
                    .mean_all()
                    .unwrap()
            }
        };
        loss.backward().unwrap()
    }

    fn values(varmap: &VarMap) -> Vec<(String, Vec<f32>)> {
        let data = varmap.data().lock().unwrap();
        let mut all: Vec<_> = data
            .iter()
            .map(|(name, var)| {
                let v = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                (name.clone(), v)
            })
            .collect();
        all.sort_by(|a, b| a.0.cmp(&b.0));
        all
    }

    #[test]
    fn td_step_takes_the_autograd_step() {
        let (obs_dim, dev) = (3, Device::Cpu);
        let mut rng = StdRng::seed_from_u64(7);
        let mut rb = ReplayBuffer::new(64, obs_dim);
        for k in 0..64 {
            let s: Vec<f32> = (0..obs_dim).map(|_| rng.random_range(-2.0..2.0)).collect();
            let s2: Vec<f32> = (0..obs_dim).map(|_| rng.random_range(-2.0..2.0)).collect();
            rb.push(&s, k % 3, rng.random_range(-1.0..3.0), &s2, k % 7 == 0);
        }
        for (loss, double_q) in [(TdLoss::Huber, true), (TdLoss::Mse, false)] {
            let cfg = DqnConfig {
                loss,
                double_q,
                hidden: vec![16, 8],
                ..Default::default()
            };
            let net = |varmap: &VarMap| {
                let vb = VarBuilder::from_varmap(varmap, DType::F32, &dev).pp(Q_PREFIX);
                QPolicy::new(obs_dim, &cfg.hidden, 3, cfg.activation, vb).unwrap()
            };
            let (ours, theirs, target) = (VarMap::new(), VarMap::new(), VarMap::new());
            let (q_ours, q_theirs, q_target) = (net(&ours), net(&theirs), net(&target));
            uniform_fan_in_mlp(&ours, Q_PREFIX, &q_ours.net, &mut StdRng::seed_from_u64(1))
                .unwrap();
            uniform_fan_in_mlp(&target, Q_PREFIX, &q_target.net, &mut rng).unwrap();
            sync_target(&ours, &theirs, 1.0).unwrap();
            let adam = |varmap: &VarMap| {
                Adam::new(
                    varmap.all_vars(),
                    AdamConfig {
                        lr: 0.01,
                        max_grad_norm: Some(0.5),
                        ..Default::default()
                    },
                )
            };
            let (mut opt_ours, mut opt_theirs) = (adam(&ours), adam(&theirs));
            let mut sample = Sample::default();
            for _ in 0..5 {
                rb.sample_into(32, &mut rng, &mut sample);
                td_step(&q_ours, &q_target, &mut opt_ours, &sample, &cfg, obs_dim).unwrap();
                let grads = autograd_td_step(&q_theirs, &q_target, &sample, &cfg, obs_dim);
                opt_theirs.step(&grads).unwrap();
            }
            for ((name, a), (_, b)) in values(&ours).iter().zip(values(&theirs)) {
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() < 1e-5, "{loss:?} {name}: {x} vs {y}");
                }
            }
        }
    }
}
