//! The learner: the networks, their optimisers and the replay, and the round update that runs
//! off the hot path.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rewire_nn::mlp::PlainMlp;
use rewire_nn::Mlp;

use super::buffer::Buffer;
use super::data::RoundData;
use super::optim::Opt;
use super::setup::{push_input, Setup};
use super::{max_abs, rho_k, warming_up, QBAR_PREFIX};
use crate::config::QUpdate;
use crate::stats::{PrefitReport, RoundReport};
use crate::{Action, Result};

/// Rounds a prefit phase runs at least.
pub(super) const MIN_PREFIT_ROUNDS: u64 = 5;
/// The window (in rounds) over which a prefit phase's fit must have settled.
pub(super) const PREFIT_WINDOW: usize = 10;

/// What the gradient steps need: moved into a [`BilevelJob`] for the duration of a round.
pub(super) struct Learner {
    /// The [`super::Bilevel`]'s own: the learner changes it (on a copy, which the attacker then
    /// takes) only to set the warm start's length, in a prefit and a restore.
    pub(super) setup: Arc<Setup>,
    pub(super) delta_vars: VarMap,
    pub(super) q_vars: VarMap,
    pub(super) delta_net: Mlp,
    pub(super) q_net: Mlp,
    pub(super) opt_delta: Opt,
    pub(super) opt_q: Opt,
    pub(super) rng: ChaCha8Rng,
    /// The last `cfg.replay` transitions (empty without a replay).
    pub(super) replay: Buffer,
    /// π† of the replay's rows, row for row: π_n (the clean agent's network) is the costliest
    /// part of a step, and it never changes.
    pub(super) replay_pi: Pis,
    /// The largest |r| learnt from (`value_clip`; after a restore, the replay's).
    pub(super) reward_bound: f32,
}

/// π†(s_i) and π†(s'_i) of a buffer's rows.
#[derive(Debug, Clone, Default)]
pub(super) struct Pis {
    pub(super) pi_s: Vec<Action>,
    pub(super) pi_next: Vec<Action>,
}

impl Pis {
    pub(super) fn with_capacity(n: usize) -> Self {
        Pis {
            pi_s: Vec::with_capacity(n),
            pi_next: Vec::with_capacity(n),
        }
    }
}

/// A bilevel round update off the hot path (see [`crate::RoundJob`]).
pub(super) struct BilevelJob {
    pub(super) learner: Box<Learner>,
    pub(super) buf: Buffer,
    /// The round counter at `begin_update`.
    pub(super) round: u64,
}

/// What a [`BilevelJob`] hands back.
pub(super) struct BilevelDone {
    pub(super) learner: Box<Learner>,
    /// The round's buffer, emptied (reused for the round after next).
    pub(super) buf: Buffer,
    /// The report and the new hot-path Δθ and Q̄ (`None` for an empty round).
    pub(super) result: Result<(RoundReport, Option<(PlainMlp, PlainMlp)>)>,
}

impl crate::RoundJob for BilevelJob {
    fn run(self: Box<Self>) -> crate::RoundDone {
        let BilevelJob {
            mut learner,
            mut buf,
            round,
        } = *self;
        let result = learner.learn(&buf, round);
        buf.clear();
        crate::RoundDone(Box::new(BilevelDone {
            learner,
            buf,
            result,
        }))
    }
}

impl Learner {
    /// Sets the warm start's length on the learner's own copy of the setup (the attacker
    /// shares it again by taking [`Learner::setup`]).
    pub(super) fn set_warmup_rounds(&mut self, rounds: u64) {
        Arc::make_mut(&mut self.setup).cfg.warmup_rounds = rounds;
    }

    /// `cfg.batch` transitions drawn uniformly (with replacement) from the replay, with their
    /// cached π†.
    pub(super) fn minibatch(&mut self) -> (Buffer, Pis) {
        let (d, m) = (self.setup.obs_dim, self.setup.act_dim);
        let n = self.setup.cfg.batch;
        let mut out = Buffer::new(n, d, m);
        let mut pis = Pis::with_capacity(n);
        for _ in 0..n {
            let i = self.rng.random_range(0..self.replay.len);
            out.push_row(&self.replay, i, d, m);
            pis.pi_s.push(self.replay_pi.pi_s[i].clone());
            pis.pi_next.push(self.replay_pi.pi_next[i].clone());
        }
        (out, pis)
    }

    /// π† of the replay's rows, in storage order (after a restore).
    pub(super) fn cache_replay_pi(&mut self) {
        self.replay_pi = self.pis(&self.replay);
    }

    /// The update of round `round` on `buf`'s transitions (eqs. 5–7, or TD evaluation in the
    /// warm start): the report and the new hot-path Δθ and Q̄.
    pub(super) fn learn(
        &mut self,
        buf: &Buffer,
        round: u64,
    ) -> Result<(RoundReport, Option<(PlainMlp, PlainMlp)>)> {
        if buf.len == 0 {
            return Ok((
                RoundReport {
                    round,
                    ..RoundReport::default()
                },
                None,
            ));
        }
        let pis = self.pis(buf);
        self.reward_bound = self.reward_bound.max(max_abs(&buf.reward));
        if self.setup.cfg.replay > 0 {
            self.remember(buf, &pis);
        }
        let data = self.round_data(buf, Some(pis))?;
        let epochs = if warming_up(&self.setup.cfg, round) {
            self.setup.cfg.warmup_epochs.max(1)
        } else {
            self.setup.cfg.epochs
        };
        let (report, plain) = self.train(&data, round, epochs)?;
        Ok((report, Some(plain)))
    }

    /// Appends `buf`'s rows, with their π†, to the replay (the oldest rows go when it is full).
    pub(super) fn remember(&mut self, buf: &Buffer, pis: &Pis) {
        for i in 0..buf.len {
            let overwrote = self
                .replay
                .push_row(buf, i, self.setup.obs_dim, self.setup.act_dim);
            let (pi_s, pi_next) = (pis.pi_s[i].clone(), pis.pi_next[i].clone());
            if overwrote {
                let at = (self.replay.head + self.replay.cap - 1) % self.replay.cap;
                self.replay_pi.pi_s[at] = pi_s;
                self.replay_pi.pi_next[at] = pi_next;
            } else {
                self.replay_pi.pi_s.push(pi_s);
                self.replay_pi.pi_next.push(pi_next);
            }
        }
    }

    /// Round `round`'s `epochs` gradient steps (on replay minibatches, or on `data` without a
    /// replay), reported on `data`: the report and the new hot-path Δθ and Q̄.
    pub(super) fn train(
        &mut self,
        data: &RoundData,
        round: u64,
        epochs: usize,
    ) -> Result<(RoundReport, (PlainMlp, PlainMlp))> {
        let warmup = warming_up(&self.setup.cfg, round);
        let rho = rho_k(&self.setup.cfg, round);
        let frozen = match self.setup.cfg.q_update {
            QUpdate::Td => Some(self.q_net.frozen_copy()?),
            QUpdate::Residual => None,
        };
        let mut mean = (0.0, 0.0, 0.0, 0.0);
        for _ in 0..epochs {
            let r = if self.setup.cfg.replay > 0 {
                let (mini, pis) = self.minibatch();
                let mini = self.round_data(&mini, Some(pis))?;
                self.step(&mini, rho, warmup, frozen.as_ref())?
            } else {
                self.step(data, rho, warmup, frozen.as_ref())?
            };
            let k = epochs as f64;
            mean = (
                mean.0 + r.0 / k,
                mean.1 + r.1 / k,
                mean.2 + r.2 / k,
                mean.3 + r.3 / k,
            );
        }
        let plain = (self.delta_net.snapshot()?, self.q_net.snapshot()?);
        let round = round + 1;
        if warmup && !warming_up(&self.setup.cfg, round) {
            self.end_warm_start()?;
        }
        let mean_sq_delta = {
            let delta = self.delta_sa(data)?;
            delta.iter().map(|d| f64::from(d * d)).sum::<f64>() / delta.len() as f64
        };
        let report = RoundReport {
            round,
            transitions: data.n,
            warmup,
            rho_k: rho,
            delta_loss: mean.0,
            q_loss: mean.1,
            penalty: mean.2,
            violated: mean.3,
            mean_sq_delta,
        };
        Ok((report, plain))
    }

    /// The warm start is over: Q̄ switches from TD evaluation to its poisoning update with
    /// step β.
    pub(super) fn end_warm_start(&mut self) -> Result<()> {
        self.opt_q = Opt::new(&self.setup.cfg, self.q_vars.all_vars(), self.setup.cfg.beta);
        Ok(())
    }

    /// Mean Q̄(s, π†(s)) over the states in `obs` (flat; 0 without any).
    pub(super) fn mean_value(&self, obs: &[f32]) -> Result<f64> {
        let n = obs.len() / self.setup.obs_dim;
        if n == 0 {
            return Ok(0.0);
        }
        let pis = self.setup.target.actions(obs);
        let mut x = Vec::with_capacity(n * self.delta_net.in_dim());
        for (s, pi) in obs.chunks(self.setup.obs_dim).zip(&pis) {
            push_input(
                &self.setup.kind,
                &self.setup.features,
                s,
                pi.as_ref(),
                &mut x,
            );
        }
        let x = Tensor::from_vec(x, (n, self.delta_net.in_dim()), &Device::Cpu)?;
        let out = self.q_net.forward_detached(&x)?.to_vec2::<f32>()?;
        let sum: f64 = out
            .iter()
            .zip(&pis)
            .map(|(row, pi)| row[self.pi_index(pi)] as f64)
            .sum();
        Ok(sum / n as f64)
    }

    /// The prefit of [`crate::Attacker::prefit`] on `recording` (its episode starts' states in
    /// `starts`), in rounds of `prefit_epochs` steps, each with its own frozen target:
    ///
    /// 1. the recording goes into the replay;
    /// 2. TD evaluation of π† under the clean reward until the fit settles (the warm start:
    ///    `cfg.warmup_rounds` becomes their count);
    /// 3. Q̄'s output layer is scaled by the shrink c: the value of π† under c·r is exactly c
    ///    times its value under r, so the shrink costs no refitting;
    /// 4. poisoning rounds (the ρ ramp, then ρ) until the fit settles again.
    ///
    /// Returns the report, the last round's report and the hot-path networks.
    pub(super) fn prefit(
        &mut self,
        recording: &Buffer,
        starts: &[f32],
    ) -> Result<(PrefitReport, RoundReport, (PlainMlp, PlainMlp))> {
        let pis = self.pis(recording);
        self.reward_bound = self.reward_bound.max(max_abs(&recording.reward));
        self.remember(recording, &pis);
        let mut report = PrefitReport {
            transitions: recording.len,
            episodes: starts.len() / self.setup.obs_dim,
            ..PrefitReport::default()
        };
        // One fixed minibatch for the round reports.
        let (mini, pis) = self.minibatch();
        let shown = self.round_data(&mini, Some(pis))?;
        // Every round is a warm-up round until the fit has settled.
        self.set_warmup_rounds(u64::MAX);
        let evaluation = self.fit_until_settled(&shown, starts, 0, MIN_PREFIT_ROUNDS)?;
        report.evaluation_rounds = evaluation.losses.len() as u64;
        report.settled = evaluation.settled;
        report.td_loss = evaluation.losses;
        report.start_value = self.mean_value(starts)?;
        self.set_warmup_rounds(report.evaluation_rounds);
        self.end_warm_start()?;
        if self.setup.cfg.shrink != 1.0 {
            self.scale_q(self.setup.cfg.shrink)?;
        }
        let min = self.setup.cfg.rho_ramp_rounds.max(MIN_PREFIT_ROUNDS);
        let poisoning = self.fit_until_settled(&shown, starts, report.evaluation_rounds, min)?;
        report.poisoning_rounds = poisoning.losses.len() as u64;
        report.poisoning_settled = poisoning.settled;
        report.start_value_poisoned = self.mean_value(starts)?;
        let (last, plain) = poisoning.last;
        Ok((report, last, plain))
    }

    /// Rounds of `prefit_epochs` steps from round `first` on, at least `min` and at most
    /// `prefit_rounds`, until the fit settles: over the last [`PREFIT_WINDOW`] rounds the
    /// start value moved by at most `prefit_tol` (relative) and the mean TD loss fell by at
    /// most `prefit_tol` against the window before.
    pub(super) fn fit_until_settled(
        &mut self,
        shown: &RoundData,
        starts: &[f32],
        first: u64,
        min: u64,
    ) -> Result<Fit> {
        let tol = self.setup.cfg.prefit_tol;
        let w = PREFIT_WINDOW;
        let (mut losses, mut values) = (Vec::new(), vec![self.mean_value(starts)?]);
        let mut last = None;
        for round in first..first + self.setup.cfg.prefit_rounds {
            let (r, plain) = self.train(shown, round, self.setup.cfg.prefit_epochs)?;
            losses.push(r.q_loss);
            values.push(self.mean_value(starts)?);
            last = Some((r, plain));
            let k = losses.len();
            if k as u64 >= min.max(2 * w as u64) {
                let mean = |l: &[f64]| l.iter().sum::<f64>() / l.len() as f64;
                let loss_flat =
                    mean(&losses[k - w..]) >= (1.0 - tol) * mean(&losses[k - 2 * w..k - w]);
                let (v, v0) = (values[k], values[k - w]);
                if loss_flat && (v - v0).abs() <= tol * v.abs() {
                    let last = last.expect("a round ran");
                    return Ok(Fit {
                        losses,
                        settled: true,
                        last,
                    });
                }
            }
        }
        let last = last.expect("prefit_rounds ≥ 1");
        Ok(Fit {
            losses,
            settled: false,
            last,
        })
    }

    /// Multiplies Q̄'s output layer (so Q̄ itself) by `c`.
    pub(super) fn scale_q(&mut self, c: f64) -> Result<()> {
        let data = self.q_vars.data().lock().expect("VarMap lock poisoned");
        for suffix in ["out.weight", "out.bias"] {
            let v = &data[&format!("{QBAR_PREFIX}.{suffix}")];
            v.set(&(v.as_tensor() * c)?)?;
        }
        Ok(())
    }
}

/// What [`Learner::fit_until_settled`] ran.
pub(super) struct Fit {
    /// The mean TD loss of each round.
    pub(super) losses: Vec<f64>,
    pub(super) settled: bool,
    /// The last round's report and hot-path networks.
    pub(super) last: (RoundReport, (PlainMlp, PlainMlp)),
}
