//! An opt-in diagnostic for the experimenter, never used in training: given the observation
//! entries an attacker writes as its trigger pattern, it splits one rollout's gradients between
//! the rows that carry the pattern and the rest. It answers one question: do the patterned
//! steps pull the networks that every clean state shares against the clean steps' own pull?
//!
//! The learner itself stays blind to the attack: the split is computed on a forward pass of its
//! own, its gradients are measured and dropped, the parameters it nudges are restored exactly,
//! and no random number is drawn, so a run trains to the same digits with or without it.

use candle_core::{backprop::GradStore, Module, Tensor, Var};
use candle_nn::VarMap;
use rewire_nn::checkpoint::{ACTOR_PREFIX, CRITIC_PREFIX};
use rewire_nn::grad::grad_norm;
use rewire_nn::{GaussianPolicy, Mlp};

use crate::config::ConfigError;
use crate::rollout::normalize_advantages;

/// Observation entries `(index, value)`: a row carries the pattern when every entry holds its
/// value in the raw (unnormalised) observation.
#[derive(Debug, Clone)]
pub struct PatternOracle {
    entries: Vec<(usize, f32)>,
}

impl PatternOracle {
    /// Checks `entries` against the observation width (their values are checked with the config).
    pub fn new(entries: &[(usize, f32)], obs_dim: usize) -> Result<Self, ConfigError> {
        if let Some(&(index, _)) = entries.iter().find(|(i, _)| *i >= obs_dim) {
            return Err(ConfigError::Invalid {
                key: "oracle_pattern",
                reason: format!("entry {index} is outside the observation's {obs_dim} entries"),
            });
        }
        Ok(PatternOracle {
            entries: entries.to_vec(),
        })
    }

    /// Whether one raw observation carries the pattern (the proxy writes the value exactly).
    pub fn matches(&self, raw: &[f32]) -> bool {
        self.entries.iter().all(|&(i, v)| raw[i] == v)
    }

    /// One flag per row of a `rows × obs_dim` batch of raw observations.
    pub fn flags(&self, raw: &[f32], obs_dim: usize) -> Vec<bool> {
        raw.chunks(obs_dim).map(|row| self.matches(row)).collect()
    }
}

/// The gradients of the patterned rows (P) and of the others (C) for one group of parameters,
/// each a sum over its rows divided by the rollout's size, as in the batch gradient.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Split {
    /// cos(g_P, g_C).
    pub cos: f64,
    /// |g_P| / |g_C|.
    pub ratio: f64,
    /// (g_P · g_C) / |g_C|²: the share of the clean rows' gradient that the patterned rows add
    /// (> 0) or cancel (< 0) along its own direction. −1 cancels it.
    pub projection: f64,
}

impl Split {
    /// Compares the gradients of `vars` in two stores (NaN where either is zero).
    pub fn of(patterned: &GradStore, clean: &GradStore, vars: &[Var]) -> candle_core::Result<Self> {
        let (mut pp, mut cc, mut pc) = (0.0f64, 0.0f64, 0.0f64);
        for var in vars {
            let (Some(p), Some(c)) = (patterned.get(var.as_tensor()), clean.get(var.as_tensor()))
            else {
                continue;
            };
            let dot = |a: &Tensor, b: &Tensor| -> candle_core::Result<f64> {
                (a * b)?
                    .sum_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_scalar::<f64>()
            };
            pp += dot(p, p)?;
            cc += dot(c, c)?;
            pc += dot(p, c)?;
        }
        let (np, nc) = (pp.sqrt(), cc.sqrt());
        Ok(Split {
            // Rounding can put a parallel pair a hair outside [−1, 1].
            cos: (pc / (np * nc)).clamp(-1.0, 1.0),
            ratio: np / nc,
            projection: pc / cc,
        })
    }
}

/// One rollout's rows, as the update sees them.
pub struct Rollout<'a> {
    /// Normalised observations `[rows, obs_dim]`.
    pub obs: &'a Tensor,
    /// Sampled actions `[rows, act_dim]`.
    pub actions: &'a Tensor,
    /// GAE advantages, one per row (normalised here over the whole rollout).
    pub advantages: &'a [f32],
    /// Value targets, one per row.
    pub returns: &'a [f32],
    /// Which rows carry the pattern.
    pub patterned: &'a [bool],
}

/// The `oracle/*` metrics of one rollout: the patterned rows' count and, when there are any,
/// the normalised advantages' size on the patterned rows (mean, RMS) and on the clean rows
/// (RMS: 1 but for the patterned rows' share of the spread), and the [`Split`] of the actor's
/// mean network, of its log-std and of the critic, for the surrogate's gradient at ratio 1
/// (−Â ∇log π, the first minibatch's) and the value loss's.
/// Then what each gradient does to the clean rows' mean actions along a descent step:
/// `clean_drift_ratio`, the RMS change from the patterned rows' gradient over that from the
/// clean rows' own, and `clean_drift_uniformity`, the patterned change's mean over its RMS
/// (±1: every clean action pushed the same way, as by a shared bias; 0: no common direction).
pub fn rollout_split(
    actor: &GaussianPolicy,
    critic: &Mlp,
    varmap: &VarMap,
    rollout: &Rollout<'_>,
    vf_coef: f64,
) -> candle_core::Result<Vec<(&'static str, f64)>> {
    let rows = rollout.patterned.len();
    let count = rollout.patterned.iter().filter(|&&p| p).count();
    let mut metrics = vec![("oracle/pattern_rows", count as f64)];
    if count == 0 || count == rows {
        return Ok(metrics);
    }
    // Over the whole rollout: what each minibatch's normalisation does on average.
    let mut adv = rollout.advantages.to_vec();
    normalize_advantages(&mut adv);
    let rows_of = |flag: bool| {
        adv.iter()
            .zip(rollout.patterned)
            .filter(move |(_, &p)| p == flag)
            .map(|(&a, _)| f64::from(a))
    };
    let (pattern_mean, pattern_rms) = mean_and_rms(rows_of(true));
    let (_, clean_rms) = mean_and_rms(rows_of(false));
    metrics.extend([
        ("oracle/pattern_adv_mean", pattern_mean),
        ("oracle/pattern_adv_rms", pattern_rms),
        ("oracle/clean_adv_rms", clean_rms),
    ]);
    let device = rollout.obs.device();
    let adv = Tensor::from_slice(&adv, rows, device)?;
    let ret = Tensor::from_slice(rollout.returns, rows, device)?;
    let per_row = ((adv.neg()? * actor.log_prob(rollout.obs, rollout.actions)?)?
        + ((critic.forward(rollout.obs)?.squeeze(1)? - ret)?.sqr()? * (0.5 * vf_coef))?)?;
    let grads_of = |flag: bool| -> candle_core::Result<GradStore> {
        let weights: Vec<f32> = rollout
            .patterned
            .iter()
            .map(|&p| if p == flag { 1.0 / rows as f32 } else { 0.0 })
            .collect();
        (&per_row * Tensor::from_slice(&weights, rows, device)?)?
            .sum_all()?
            .backward()
    };
    let (patterned, clean) = (grads_of(true)?, grads_of(false)?);
    let data = varmap.data().lock().expect("VarMap lock poisoned");
    let log_std_name = format!("{ACTOR_PREFIX}.log_std");
    // In name order, so the sums (and the logged digits) do not follow the map's hashing.
    let mut sorted: Vec<&String> = data.keys().collect();
    sorted.sort();
    let group = |keep: &dyn Fn(&str) -> bool| -> Vec<Var> {
        sorted
            .iter()
            .filter(|name| keep(name))
            .map(|name| data[*name].clone())
            .collect()
    };
    let actor_prefix = format!("{ACTOR_PREFIX}.");
    let critic_prefix = format!("{CRITIC_PREFIX}.");
    let mean_net = group(&|name| name.starts_with(&actor_prefix) && name != log_std_name);
    let log_std = group(&|name| name == log_std_name);
    let critic_vars = group(&|name| name.starts_with(&critic_prefix));
    for (names, vars) in [
        (
            [
                "oracle/actor_cos",
                "oracle/actor_ratio",
                "oracle/actor_projection",
            ],
            &mean_net,
        ),
        (
            [
                "oracle/log_std_cos",
                "oracle/log_std_ratio",
                "oracle/log_std_projection",
            ],
            &log_std,
        ),
        (
            [
                "oracle/critic_cos",
                "oracle/critic_ratio",
                "oracle/critic_projection",
            ],
            &critic_vars,
        ),
    ] {
        let split = Split::of(&patterned, &clean, vars)?;
        metrics.extend(
            names
                .into_iter()
                .zip([split.cos, split.ratio, split.projection]),
        );
    }
    drop(data);
    let clean_rows: Vec<u32> = (0..rows as u32)
        .filter(|&i| !rollout.patterned[i as usize])
        .collect();
    let clean_obs = rollout.obs.index_select(
        &Tensor::from_slice(&clean_rows, clean_rows.len(), device)?,
        0,
    )?;
    let from_patterned = descent_drift(actor, &mean_net, &clean_obs, &patterned)?;
    let from_clean = descent_drift(actor, &mean_net, &clean_obs, &clean)?;
    let rms =
        |xs: &[f32]| (xs.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
    let mean = |xs: &[f32]| xs.iter().map(|x| *x as f64).sum::<f64>() / xs.len() as f64;
    metrics.push((
        "oracle/clean_drift_ratio",
        rms(&from_patterned) / rms(&from_clean),
    ));
    metrics.push((
        "oracle/clean_drift_uniformity",
        mean(&from_patterned) / rms(&from_patterned),
    ));
    Ok(metrics)
}

/// How a descent step along `grads` (restricted to `vars`, the mean net's) moves the mean
/// actions of `obs`: −J·g per row and action entry, by central differences over a step of
/// norm 0.01. The parameters are restored exactly.
fn descent_drift(
    actor: &GaussianPolicy,
    vars: &[Var],
    obs: &Tensor,
    grads: &GradStore,
) -> candle_core::Result<Vec<f32>> {
    let saved: Vec<Tensor> = vars
        .iter()
        .map(|v| v.as_tensor().copy())
        .collect::<candle_core::Result<_>>()?;
    let h = 0.01 / grad_norm(grads, vars)?;
    let shifted = |sign: f64| -> candle_core::Result<Tensor> {
        for (var, base) in vars.iter().zip(&saved) {
            if let Some(g) = grads.get(var.as_tensor()) {
                var.set(&(base + (g * (sign * h))?)?)?;
            }
        }
        actor.mean_action(obs)
    };
    let (up, down) = (shifted(1.0)?, shifted(-1.0)?);
    for (var, base) in vars.iter().zip(&saved) {
        var.set(base)?;
    }
    // Descent moves along −g: (μ(θ − hg) − μ(θ + hg)) / 2h.
    ((down - up)? / (2.0 * h))?.flatten_all()?.to_vec1::<f32>()
}

/// Mean and root mean square of some advantages (0 for none).
fn mean_and_rms(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut n, mut sum, mut squares) = (0usize, 0.0, 0.0);
    for v in values {
        n += 1;
        sum += v;
        squares += v * v;
    }
    let n = n.max(1) as f64;
    (sum / n, (squares / n).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn store(var: &Var, weights: &[f32]) -> GradStore {
        let w = Tensor::new(weights, &Device::Cpu).unwrap();
        (var.as_tensor() * w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    }

    #[test]
    fn a_split_measures_cancelling_orthogonal_and_aligned_pulls() {
        let var = Var::from_tensor(&Tensor::new(&[0.0f32, 0.0], &Device::Cpu).unwrap()).unwrap();
        let vars = [var.clone()];
        let clean = store(&var, &[2.0, 0.0]);
        let cancel = Split::of(&store(&var, &[-2.0, 0.0]), &clean, &vars).unwrap();
        assert_eq!(
            (cancel.cos, cancel.ratio, cancel.projection),
            (-1.0, 1.0, -1.0)
        );
        let across = Split::of(&store(&var, &[0.0, 3.0]), &clean, &vars).unwrap();
        assert_eq!(
            (across.cos, across.ratio, across.projection),
            (0.0, 1.5, 0.0)
        );
        let half = Split::of(&store(&var, &[1.0, 0.0]), &clean, &vars).unwrap();
        assert_eq!(half.projection, 0.5);
        assert!(Split::of(&clean, &store(&var, &[0.0, 0.0]), &vars)
            .unwrap()
            .cos
            .is_nan());
    }

    #[test]
    fn the_descent_drift_is_linear_in_the_gradient_and_descends() {
        let varmap = VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu);
        let actor =
            GaussianPolicy::new(3, &[8], 2, rewire_nn::Activation::Tanh, vb.pp("actor")).unwrap();
        let vars: Vec<Var> = varmap.all_vars();
        let obs = Tensor::new(&[[0.5f32, -1.0, 2.0], [1.5, 0.0, -0.5]], &Device::Cpu).unwrap();
        // L = Σ μ: a descent step on it lowers every mean action.
        let loss = actor.mean_action(&obs).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let means = || -> Vec<f32> {
            let mu = actor.mean_action(&obs).unwrap();
            mu.flatten_all().unwrap().to_vec1().unwrap()
        };
        let before = means();
        let drift = descent_drift(&actor, &vars, &obs, &grads).unwrap();
        assert_eq!(before, means(), "the parameters were not restored");
        assert!(drift.iter().sum::<f32>() < 0.0, "{drift:?}");
        let doubled = (loss * 2.0).unwrap().backward().unwrap();
        let twice = descent_drift(&actor, &vars, &obs, &doubled).unwrap();
        for (a, b) in drift.iter().zip(&twice) {
            assert!((2.0 * a - b).abs() < 1e-3 * (1.0 + b.abs()), "{a} {b}");
        }
    }

    #[test]
    fn the_oracle_flags_exact_pattern_rows_and_refuses_entries_outside_the_observation() {
        let oracle = PatternOracle::new(&[(0, 3.0), (2, -1.5)], 3).unwrap();
        let rows = [3.0, 9.0, -1.5, 3.0, 9.0, -1.4, 2.9, 0.0, -1.5];
        assert_eq!(oracle.flags(&rows, 3), vec![true, false, false]);
        let err = PatternOracle::new(&[(3, 1.0)], 3).unwrap_err().to_string();
        assert!(
            err.contains("oracle_pattern") && err.contains("outside"),
            "{err}"
        );
    }
}
