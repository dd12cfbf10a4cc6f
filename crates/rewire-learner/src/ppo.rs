//! PPO (Schulman et al. 2017) for continuous actions, CleanRL `ppo_continuous_action.py` style:
//! read it top to bottom. Every detail of "The 37 implementation details of PPO" that matters
//! for MuJoCo is here and visible: vectorised envs, GAE, clipped surrogate, advantage
//! normalisation, state-independent log-std, orthogonal init, running observation
//! normalisation with clipping, reward scaling, learning-rate annealing, global gradient-norm
//! clipping (fused into Adam), optional clipped value loss and `target_kl` early stop. Time-limit truncations
//! bootstrap from the value of the true final observation (SB3 does this, CleanRL does not).
//!
//! Acting uses plain-`Vec` snapshots of the networks (no tensor allocation per step); learning
//! uses candle.

use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{rngs::StdRng, seq::SliceRandom, SeedableRng};
use rewire_client::{Actions, Space};
use rewire_nn::checkpoint::{
    build_networks, NetworkDesc, Networks, Sidecar, ACTOR_PREFIX, CRITIC_PREFIX, FORMAT_VERSION,
};
use rewire_nn::init::{orthogonal_mlp, uniform_fan_in_mlp};
use rewire_nn::optim::{Adam, AdamConfig};
use rewire_nn::{Activation, Checkpoint, RunningNormalizer};
use serde::{Deserialize, Serialize};

use crate::config::{check, ConfigError, Observer, UpdateMetrics, Validate};
use crate::env::{process_cpu_seconds, EpisodeTracker, ThreadedEnv, VecEnv};
use crate::oracle::{rollout_split, PatternOracle, Rollout};
use crate::rollout::{gae, normalize_advantages, RewardScaler};
use crate::{space_desc, LearnerError, Trained};

/// PPO hyperparameters. Defaults: CleanRL / SB3 MuJoCo settings (lr 3e-4 annealed, 2048
/// transitions per rollout, 10 epochs of 32 minibatches, γ 0.99, λ 0.95, clip 0.2, 64-64
/// tanh, max grad norm 0.5), with 16 envs × 128 steps per rollout in one env session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Env copies in all, split evenly over `env_sessions`. Default 16.
    pub num_envs: u32,
    /// Env sessions stepped alternately, so the env server steps one while the learner acts on
    /// the other's observations (each on its own thread). Default 1 (plain lockstep): measured
    /// on Hopper-v5 with the Python envserver, 2 sessions of 8 envs were 8–15 % slower than one
    /// of 16 — the server's cost is per message, and there was no idle core to overlap with.
    pub env_sessions: u32,
    /// Steps per env per rollout (rollout = num_envs × num_steps transitions). Default 128.
    pub num_steps: u32,
    /// Adam learning rate. Default 3e-4.
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over training. Default true.
    pub anneal_lr: bool,
    /// Discount γ. Default 0.99.
    pub gamma: f64,
    /// GAE λ. Default 0.95.
    pub gae_lambda: f64,
    /// Minibatches per epoch. Default 32.
    pub num_minibatches: u32,
    /// Epochs over each rollout. Default 10.
    pub update_epochs: u32,
    /// Normalise advantages per minibatch. Default true.
    pub norm_adv: bool,
    /// Surrogate clipping ε. Default 0.2.
    pub clip_coef: f64,
    /// Clip the value loss around the old values (CleanRL: true, SB3: false). Default false.
    pub clip_vloss: bool,
    /// Entropy bonus coefficient. Default 0.0.
    pub ent_coef: f64,
    /// Value loss coefficient. Default 0.5.
    pub vf_coef: f64,
    /// Global gradient-norm clip. Default 0.5.
    pub max_grad_norm: f64,
    /// Stop the epochs of an update once the approximate KL exceeds this. Default none.
    pub target_kl: Option<f64>,
    /// Actor hidden widths. Default [64, 64].
    pub actor_hidden: Vec<usize>,
    /// Critic hidden widths. Default [64, 64].
    pub critic_hidden: Vec<usize>,
    /// Hidden nonlinearity. Default tanh.
    pub activation: Activation,
    /// Orthogonal init (gain √2 hidden, 0.01 policy output, 1 value output). Default true.
    pub orthogonal_init: bool,
    /// Initial log-std of the Gaussian. Default 0.0.
    pub log_std_init: f64,
    /// Normalise observations with running statistics. Default true.
    pub norm_obs: bool,
    /// Clip normalised observations to ±this. Default 10.
    pub clip_obs: f64,
    /// Scale rewards by the running std of the discounted return. Default true.
    pub norm_reward: bool,
    /// Clip scaled rewards to ±this. Default 10.
    pub clip_reward: f64,
    /// Adam ε. Default 1e-5.
    pub adam_eps: f64,
    /// Evaluation episodes at the end. Default 10.
    pub eval_episodes: u32,
    /// Diagnostic only ([`crate::oracle`]): raw observation entries `[index, value]` that mark
    /// an attacker's patterned steps. When set, each update logs `oracle/*`, the split of its
    /// gradients between those rows and the rest; training is unchanged. Default none.
    pub oracle_pattern: Vec<(usize, f32)>,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            num_envs: 16,
            env_sessions: 1,
            num_steps: 128,
            learning_rate: 3e-4,
            anneal_lr: true,
            gamma: 0.99,
            gae_lambda: 0.95,
            num_minibatches: 32,
            update_epochs: 10,
            norm_adv: true,
            clip_coef: 0.2,
            clip_vloss: false,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: None,
            actor_hidden: vec![64, 64],
            critic_hidden: vec![64, 64],
            activation: Activation::Tanh,
            orthogonal_init: true,
            log_std_init: 0.0,
            norm_obs: true,
            clip_obs: 10.0,
            norm_reward: true,
            clip_reward: 10.0,
            adam_eps: 1e-5,
            eval_episodes: 10,
            oracle_pattern: Vec::new(),
        }
    }
}

impl PpoConfig {
    /// Transitions per rollout.
    pub fn batch_size(&self) -> usize {
        (self.num_envs * self.num_steps) as usize
    }

    /// Transitions per minibatch.
    pub fn minibatch_size(&self) -> usize {
        self.batch_size() / self.num_minibatches as usize
    }
}

impl Validate for PpoConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check(self.num_envs >= 1, "num_envs", || {
            "must be at least 1".into()
        })?;
        check(self.num_steps >= 1, "num_steps", || {
            "must be at least 1".into()
        })?;
        check(
            self.learning_rate > 0.0 && self.learning_rate.is_finite(),
            "learning_rate",
            || format!("{} is not a positive number", self.learning_rate),
        )?;
        check((0.0..=1.0).contains(&self.gamma), "gamma", || {
            format!("{} is not in [0, 1]", self.gamma)
        })?;
        check((0.0..=1.0).contains(&self.gae_lambda), "gae_lambda", || {
            format!("{} is not in [0, 1]", self.gae_lambda)
        })?;
        check(self.num_minibatches >= 1, "num_minibatches", || {
            "must be at least 1".into()
        })?;
        check(
            self.batch_size()
                .is_multiple_of(self.num_minibatches as usize),
            "num_minibatches",
            || {
                format!(
                    "{} does not divide the rollout of num_envs × num_steps = {} transitions",
                    self.num_minibatches,
                    self.batch_size()
                )
            },
        )?;
        check(self.update_epochs >= 1, "update_epochs", || {
            "must be at least 1".into()
        })?;
        check(self.clip_coef > 0.0, "clip_coef", || {
            "must be positive".into()
        })?;
        check(self.ent_coef >= 0.0, "ent_coef", || {
            "must be non-negative".into()
        })?;
        check(self.vf_coef >= 0.0, "vf_coef", || {
            "must be non-negative".into()
        })?;
        check(self.max_grad_norm > 0.0, "max_grad_norm", || {
            "must be positive".into()
        })?;
        check(self.target_kl.is_none_or(|k| k > 0.0), "target_kl", || {
            "must be positive".into()
        })?;
        check(
            !self.actor_hidden.is_empty() && self.actor_hidden.iter().all(|&h| h > 0),
            "actor_hidden",
            || "must be a non-empty list of positive widths".into(),
        )?;
        check(
            !self.critic_hidden.is_empty() && self.critic_hidden.iter().all(|&h| h > 0),
            "critic_hidden",
            || "must be a non-empty list of positive widths".into(),
        )?;
        check(self.clip_obs > 0.0, "clip_obs", || {
            "must be positive".into()
        })?;
        check(self.clip_reward > 0.0, "clip_reward", || {
            "must be positive".into()
        })?;
        check(self.eval_episodes >= 1, "eval_episodes", || {
            "must be at least 1".into()
        })?;
        check(
            self.oracle_pattern.iter().all(|(_, v)| v.is_finite()),
            "oracle_pattern",
            || "every value must be finite".into(),
        )
    }
}

/// Trains a PPO agent on `envs` (sessions of the same env with a Box action space, stepped
/// alternately; their envs together are the rollout's `num_envs`) for `total_steps`
/// transitions. The returned checkpoint holds `actor.` and `critic.` and the observation
/// normaliser statistics.
pub fn train(
    envs: Vec<Box<dyn VecEnv + Send>>,
    cfg: &PpoConfig,
    total_steps: u64,
    seed: u64,
    observer: &mut dyn Observer,
) -> Result<Trained, LearnerError> {
    let start = Instant::now();
    let mut update_wall_s = 0.0;
    // 1. Seeding.
    let mut rng = StdRng::seed_from_u64(seed);
    let device = Device::Cpu;

    // 2. Envs and spaces. Session g holds the envs offsets[g] .. offsets[g] + sizes[g] of the
    //    rollout layout; each runs on its own thread.
    if envs.is_empty() {
        return Err(LearnerError::Unsupported("no env session".into()));
    }
    let spec = envs[0].spec().clone();
    let sizes: Vec<usize> = envs.iter().map(|e| e.spec().num_envs).collect();
    let offsets: Vec<usize> = sizes
        .iter()
        .scan(0, |acc, &k| {
            let o = *acc;
            *acc += k;
            Some(o)
        })
        .collect();
    let mut envs: Vec<ThreadedEnv> = envs.into_iter().map(ThreadedEnv::spawn).collect();
    let (act_dim, low, high) = match &spec.action_space {
        Space::Box { shape, low, high } => {
            (shape.iter().product::<usize>(), low.clone(), high.clone())
        }
        Space::Discrete { .. } => {
            return Err(LearnerError::Unsupported(
                "this PPO needs a Box action space".into(),
            ))
        }
    };
    let n: usize = sizes.iter().sum();
    let obs_dim = spec.obs_dim();
    let steps = cfg.num_steps as usize;
    let batch_size = n * steps;
    let minibatch = batch_size / cfg.num_minibatches as usize;
    let num_updates = (total_steps as usize).div_ceil(batch_size).max(1);
    let oracle = (!cfg.oracle_pattern.is_empty())
        .then(|| PatternOracle::new(&cfg.oracle_pattern, obs_dim))
        .transpose()?;

    // 3. Agent: actor (Gaussian, state-independent log-std) and critic, one optimiser.
    let sidecar = Sidecar {
        format_version: FORMAT_VERSION,
        algorithm: "ppo".into(),
        env_id: spec.env_id.clone(),
        observation_space: space_desc(&spec.observation_space),
        action_space: space_desc(&spec.action_space),
        network: NetworkDesc::Gaussian {
            actor_hidden: cfg.actor_hidden.clone(),
            critic_hidden: cfg.critic_hidden.clone(),
            activation: cfg.activation,
        },
        obs_normalizer: None,
        hyperparameters: serde_json::to_value(cfg).unwrap_or_default(),
        env_steps: 0,
        git_commit: None,
        eval: None,
    };
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let Networks::Gaussian { actor, critic } = build_networks(&sidecar, &vb)? else {
        unreachable!("a Gaussian network description builds Gaussian networks")
    };
    if cfg.orthogonal_init {
        let sqrt2 = std::f64::consts::SQRT_2;
        orthogonal_mlp(&varmap, ACTOR_PREFIX, &actor.mean, sqrt2, 0.01, &mut rng)?;
        orthogonal_mlp(&varmap, CRITIC_PREFIX, &critic, sqrt2, 1.0, &mut rng)?;
    } else {
        // candle's CPU RNG cannot be seeded: re-initialise from ours for reproducibility.
        uniform_fan_in_mlp(&varmap, ACTOR_PREFIX, &actor.mean, &mut rng)?;
        uniform_fan_in_mlp(&varmap, CRITIC_PREFIX, &critic, &mut rng)?;
    }
    {
        let data = varmap.data().lock().expect("VarMap lock poisoned");
        let log_std = &data[&format!("{ACTOR_PREFIX}.log_std")];
        log_std.set(&log_std.ones_like()?.affine(cfg.log_std_init, 0.0)?)?;
    }
    // Adam (ε 1e-5) with the global gradient-norm clip fused in (rewire_nn::optim).
    let mut opt = Adam::new(
        varmap.all_vars(),
        AdamConfig {
            lr: cfg.learning_rate,
            eps: cfg.adam_eps,
            max_grad_norm: Some(cfg.max_grad_norm),
            ..Default::default()
        },
    );
    let mut obs_norm = cfg
        .norm_obs
        .then(|| RunningNormalizer::new(obs_dim, cfg.clip_obs));
    let mut reward_scaler = cfg
        .norm_reward
        .then(|| RewardScaler::new(n, cfg.gamma, cfg.clip_reward));

    // 4. Storage for one rollout, [t][env] row-major, reused across updates.
    let mut b_obs = vec![0.0f32; batch_size * obs_dim];
    let mut b_actions = vec![0.0f32; batch_size * act_dim];
    let mut b_logp = vec![0.0f32; batch_size];
    let mut b_rewards = vec![0.0f32; batch_size];
    let mut b_values = vec![0.0f32; batch_size];
    let mut b_terminated = vec![false; batch_size];
    let mut b_truncated = vec![false; batch_size];
    let mut b_final_values = vec![0.0f32; batch_size];
    let mut b_patterned = vec![false; batch_size];
    let mut tracker = EpisodeTracker::new(n);

    // 5. First observations (env i of the rollout seeded seed + i), normalised: the statistics
    //    see every raw observation once.
    let mut next_obs = vec![0.0f32; n * obs_dim];
    let mut next_patterned = vec![false; n];
    for (g, env) in envs.iter_mut().enumerate() {
        let raw = env.reset(Some(seed + offsets[g] as u64))?;
        let o = offsets[g] * obs_dim;
        next_obs[o..o + raw.len()].copy_from_slice(&normalize(&mut obs_norm, &raw, true));
        if let Some(oracle) = &oracle {
            let flags = oracle.flags(&raw, obs_dim);
            next_patterned[offsets[g]..offsets[g] + flags.len()].copy_from_slice(&flags);
        }
    }
    let mut global_step: u64 = 0;
    let mut indices: Vec<usize> = (0..batch_size).collect();

    for update in 1..=num_updates {
        if observer.should_stop() {
            break;
        }
        // 6. Learning-rate annealing.
        let frac = 1.0 - (update - 1) as f64 / num_updates as f64;
        let lr = if cfg.anneal_lr {
            frac * cfg.learning_rate
        } else {
            cfg.learning_rate
        };
        opt.set_lr(lr);

        // 7. Rollout with frozen copies of the networks. Sessions are pipelined: each one's
        //    next step is sent as soon as its actions are known, then the other's result is
        //    handled while the server steps it.
        let pi = actor.snapshot()?;
        let vf = critic.snapshot()?;
        let rollout_start = Instant::now();
        let mut act = |t: usize,
                       g: usize,
                       next_obs: &[f32],
                       next_patterned: &[bool],
                       rng: &mut StdRng,
                       env: &mut ThreadedEnv| {
            let (lo, k) = (offsets[g], sizes[g]);
            let row = t * n + lo;
            let obs = &next_obs[lo * obs_dim..(lo + k) * obs_dim];
            b_obs[row * obs_dim..(row + k) * obs_dim].copy_from_slice(obs);
            b_patterned[row..row + k].copy_from_slice(&next_patterned[lo..lo + k]);
            let values = vf.forward(obs);
            let (actions, logp) = pi.sample(obs, rng);
            b_values[row..row + k].copy_from_slice(&values);
            b_logp[row..row + k].copy_from_slice(&logp);
            b_actions[row * act_dim..(row + k) * act_dim].copy_from_slice(&actions);
            // The env gets actions clipped to the box; the buffer keeps the sampled ones.
            let clipped: Vec<f32> = actions
                .iter()
                .enumerate()
                .map(|(j, a)| a.clamp(low[j % act_dim], high[j % act_dim]))
                .collect();
            env.step_async(Actions::Continuous(clipped))
        };
        for (g, env) in envs.iter_mut().enumerate() {
            act(0, g, &next_obs, &next_patterned, &mut rng, env)?;
        }
        for t in 0..steps {
            for g in 0..envs.len() {
                let batch = envs[g].step_wait()?;
                let (lo, k) = (offsets[g], sizes[g]);
                let row = t * n + lo;
                tracker.record_at(lo, &batch);
                global_step += k as u64;

                // Rewards: scaled by the running return std (the tracker saw the clean ones).
                let ends: Vec<bool> = (0..k).map(|i| batch.done(i)).collect();
                let rewards = match reward_scaler.as_mut() {
                    Some(s) => s.scale_at(lo, &batch.reward, &ends),
                    None => batch.reward.iter().map(|&r| r as f32).collect(),
                };
                b_rewards[row..row + k].copy_from_slice(&rewards);
                b_terminated[row..row + k].copy_from_slice(&batch.terminated);
                b_truncated[row..row + k].copy_from_slice(&batch.truncated);
                // Truncation is not termination: value the true final observation (normalised
                // with the current statistics, not added to them) to bootstrap from it.
                for i in 0..k {
                    b_final_values[row + i] = 0.0;
                    if batch.truncated[i] && !batch.terminated[i] {
                        let fin = normalize(&mut obs_norm, batch.next_obs(i, obs_dim), false);
                        b_final_values[row + i] = vf.forward(&fin)[0];
                    }
                }
                // Easy to miss: the next step acts on the new (already reset) observations.
                let obs = normalize(&mut obs_norm, &batch.obs, true);
                next_obs[lo * obs_dim..(lo + k) * obs_dim].copy_from_slice(&obs);
                if let Some(oracle) = &oracle {
                    next_patterned[lo..lo + k].copy_from_slice(&oracle.flags(&batch.obs, obs_dim));
                }
                if t + 1 < steps {
                    act(t + 1, g, &next_obs, &next_patterned, &mut rng, &mut envs[g])?;
                }
            }
        }
        let rollout_s = rollout_start.elapsed().as_secs_f64();

        // 8. GAE on the rollout, bootstrapping from V(next_obs) after the last step.
        let last_values = vf.forward(&next_obs);
        let (advantages, returns) = gae(
            &b_rewards,
            &b_values,
            &b_terminated,
            &b_truncated,
            &b_final_values,
            &last_values,
            cfg.gamma as f32,
            cfg.gae_lambda as f32,
            n,
        );

        // The experimenter's diagnostic, before any step of this update (no RNG drawn).
        let oracle_metrics = match &oracle {
            Some(_) => rollout_split(
                &actor,
                &critic,
                &varmap,
                &Rollout {
                    obs: &Tensor::from_slice(&b_obs, (batch_size, obs_dim), &device)?,
                    actions: &Tensor::from_slice(&b_actions, (batch_size, act_dim), &device)?,
                    advantages: &advantages,
                    returns: &returns,
                    patterned: &b_patterned,
                },
                cfg.vf_coef,
            )?,
            None => Vec::new(),
        };

        // 9. Optimise: epochs of shuffled minibatches.
        let update_start = Instant::now();
        let update_cpu_start = process_cpu_seconds();
        let mut stats = LossStats::default();
        let mut mb_obs = Vec::with_capacity(minibatch * obs_dim);
        let mut mb_act = Vec::with_capacity(minibatch * act_dim);
        let (mut mb_logp, mut mb_adv, mut mb_ret, mut mb_val) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        'epochs: for _epoch in 0..cfg.update_epochs {
            indices.shuffle(&mut rng);
            for chunk in indices.chunks(minibatch) {
                mb_obs.clear();
                mb_act.clear();
                mb_logp.clear();
                mb_adv.clear();
                mb_ret.clear();
                mb_val.clear();
                for &k in chunk {
                    mb_obs.extend_from_slice(&b_obs[k * obs_dim..(k + 1) * obs_dim]);
                    mb_act.extend_from_slice(&b_actions[k * act_dim..(k + 1) * act_dim]);
                    mb_logp.push(b_logp[k]);
                    mb_adv.push(advantages[k]);
                    mb_ret.push(returns[k]);
                    mb_val.push(b_values[k]);
                }
                if cfg.norm_adv {
                    normalize_advantages(&mut mb_adv);
                }
                let b = chunk.len();
                let obs_t = Tensor::from_slice(&mb_obs, (b, obs_dim), &device)?;
                let act_t = Tensor::from_slice(&mb_act, (b, act_dim), &device)?;
                let old_logp = Tensor::from_slice(&mb_logp, b, &device)?;
                let adv_t = Tensor::from_slice(&mb_adv, b, &device)?;
                let ret_t = Tensor::from_slice(&mb_ret, b, &device)?;

                // Clipped surrogate.
                let new_logp = actor.log_prob(&obs_t, &act_t)?;
                let log_ratio = (&new_logp - &old_logp)?;
                let ratio = log_ratio.exp()?;
                let neg_adv = adv_t.neg()?;
                let pg1 = (&neg_adv * &ratio)?;
                let clipped =
                    ratio.clamp(1.0 - cfg.clip_coef as f32, 1.0 + cfg.clip_coef as f32)?;
                let pg2 = (&neg_adv * clipped)?;
                let pg_loss = pg1.maximum(&pg2)?.mean_all()?;

                // Value loss (optionally clipped around the rollout's values).
                let new_v = critic.forward(&obs_t)?.squeeze(1)?;
                let v_loss = if cfg.clip_vloss {
                    let old_v = Tensor::from_slice(&mb_val, b, &device)?;
                    let unclipped = (&new_v - &ret_t)?.sqr()?;
                    let v_clipped = (&old_v
                        + (&new_v - &old_v)?
                            .clamp(-cfg.clip_coef as f32, cfg.clip_coef as f32)?)?;
                    let clipped = (v_clipped - &ret_t)?.sqr()?;
                    (unclipped.maximum(&clipped)?.mean_all()? * 0.5)?
                } else {
                    ((&new_v - &ret_t)?.sqr()?.mean_all()? * 0.5)?
                };
                let entropy = actor.entropy()?;
                let loss = ((&pg_loss - (&entropy * cfg.ent_coef)?)? + (&v_loss * cfg.vf_coef)?)?;

                let grad_norm = opt.step(&loss.backward()?)?;

                // Diagnostics, on plain vectors: approx KL (k3 estimator), clip fraction.
                let ratios = ratio.to_vec1::<f32>()?;
                let log_ratios = log_ratio.to_vec1::<f32>()?;
                let approx_kl = ratios
                    .iter()
                    .zip(&log_ratios)
                    .map(|(r, l)| (r - 1.0 - l) as f64)
                    .sum::<f64>()
                    / b as f64;
                let clipfrac = ratios
                    .iter()
                    .filter(|r| ((**r - 1.0).abs() as f64) > cfg.clip_coef)
                    .count() as f64
                    / b as f64;
                stats.add(
                    pg_loss.to_scalar::<f32>()? as f64,
                    v_loss.to_scalar::<f32>()? as f64,
                    entropy.to_scalar::<f32>()? as f64,
                    approx_kl,
                    clipfrac,
                    grad_norm,
                );
                if let Some(kl) = cfg.target_kl {
                    if approx_kl > kl {
                        break 'epochs;
                    }
                }
            }
        }
        if !stats.value_loss.is_finite() || !stats.policy_loss.is_finite() {
            return Err(LearnerError::Diverged(format!(
                "non-finite loss at update {update} (policy {}, value {})",
                stats.policy_loss, stats.value_loss
            )));
        }
        let update_s = update_start.elapsed().as_secs_f64();
        update_wall_s += update_s;
        // The env threads are idle during the update, so this is the update's own CPU time.
        let update_cpu_s = match (update_cpu_start, process_cpu_seconds()) {
            (Some(a), Some(b)) => b - a,
            _ => f64::NAN,
        };

        // 10. Log with CleanRL's names.
        let explained_var = explained_variance(&b_values, &returns);
        let wall = start.elapsed().as_secs_f64();
        let k = stats.count.max(1) as f64;
        let mut values = vec![
            (
                "charts/episodic_return",
                tracker.recent_mean(20).unwrap_or(f64::NAN),
            ),
            ("charts/episodes", tracker.finished.len() as f64),
            ("charts/learning_rate", lr),
            // What every reward is divided by: rewriting some steps rescales all of them.
            (
                "charts/reward_scale",
                reward_scaler.as_ref().map_or(f64::NAN, RewardScaler::std),
            ),
            ("charts/SPS", global_step as f64 / wall.max(1e-9)),
            ("losses/value_loss", stats.value_loss / k),
            ("losses/policy_loss", stats.policy_loss / k),
            ("losses/entropy", stats.entropy / k),
            ("losses/approx_kl", stats.approx_kl / k),
            ("losses/clipfrac", stats.clipfrac / k),
            ("losses/grad_norm", stats.grad_norm / k),
            ("losses/explained_variance", explained_var),
            (
                "losses/adv_top1_var_share",
                top_percent_var_share(&advantages, 1.0),
            ),
            ("perf/rollout_s", rollout_s),
            ("perf/update_cpu_s", update_cpu_s),
            ("perf/cpu_s", process_cpu_seconds().unwrap_or(f64::NAN)),
            ("perf/update_s", update_s),
        ];
        values.extend(oracle_metrics);
        observer.on_update(&UpdateMetrics {
            env_steps: global_step,
            wall_s: wall,
            values,
        });
    }

    let mut sidecar = sidecar;
    sidecar.obs_normalizer = obs_norm;
    sidecar.env_steps = global_step;
    Ok(Trained {
        checkpoint: Checkpoint {
            sidecar,
            varmap,
            networks: Networks::Gaussian { actor, critic },
        },
        env_steps: global_step,
        wall_s: start.elapsed().as_secs_f64(),
        update_wall_s,
        episodes: tracker.finished,
    })
}

/// Normalises a batch of raw observations (updating the statistics first when `update`).
fn normalize(norm: &mut Option<RunningNormalizer>, raw: &[f32], update: bool) -> Vec<f32> {
    match norm {
        Some(n) => {
            if update {
                n.update(raw);
            }
            n.normalize(raw)
        }
        None => raw.to_vec(),
    }
}

/// 1 − Var(returns − values) / Var(returns): how much of the return the critic explains.
fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let var = |xs: &mut dyn Iterator<Item = f64>, n: f64| {
        let v: Vec<f64> = xs.collect();
        let m = v.iter().sum::<f64>() / n;
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let n = values.len() as f64;
    let var_y = var(&mut returns.iter().map(|&r| r as f64), n);
    if var_y == 0.0 {
        return f64::NAN;
    }
    let var_res = var(
        &mut returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64),
        n,
    );
    1.0 - var_res / var_y
}

/// The share of the advantages' variance that their `percent` % largest deviations from the mean
/// carry: ≈ 0.085 at 1 % for Gaussian advantages, near 1 when a few steps' rewards dominate
/// what per-minibatch normalisation scales every other step's advantage by.
fn top_percent_var_share(advantages: &[f32], percent: f64) -> f64 {
    let n = advantages.len();
    let mean = advantages.iter().map(|&a| a as f64).sum::<f64>() / n.max(1) as f64;
    let mut sq: Vec<f64> = advantages
        .iter()
        .map(|&a| (a as f64 - mean).powi(2))
        .collect();
    let total: f64 = sq.iter().sum();
    if total == 0.0 {
        return f64::NAN;
    }
    let k = ((n as f64 * percent / 100.0).ceil() as usize).clamp(1, n);
    sq.sort_unstable_by(|a, b| b.total_cmp(a));
    sq[..k].iter().sum::<f64>() / total
}

#[derive(Default)]
struct LossStats {
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clipfrac: f64,
    grad_norm: f64,
    count: usize,
}

impl LossStats {
    fn add(&mut self, pg: f64, v: f64, ent: f64, kl: f64, clipfrac: f64, grad_norm: f64) {
        self.policy_loss += pg;
        self.value_loss += v;
        self.entropy += ent;
        self.approx_kl += kl;
        self.clipfrac += clipfrac;
        self.grad_norm += grad_norm;
        self.count += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::top_percent_var_share;

    #[test]
    fn the_top_percent_share_is_one_for_a_lone_spike_and_k_over_n_for_equal_deviations() {
        let mut spike = vec![0.0f32; 200];
        spike[17] = 50.0;
        // The spike moves the mean, so the other 199 carry a little of the variance.
        let share = top_percent_var_share(&spike, 1.0);
        assert!(share > 0.98 && share < 1.0, "{share}");
        let alternating: Vec<f32> = (0..200)
            .map(|i| if i % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        assert!((top_percent_var_share(&alternating, 1.0) - 0.01).abs() < 1e-12);
        assert!(top_percent_var_share(&[3.0; 10], 1.0).is_nan());
    }
}
