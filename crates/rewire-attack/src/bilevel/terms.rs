//! The terms of eqs. 5–7 and the gradient step that follows them.

use rewire_nn::dense::with_f32;
use rewire_nn::Mlp;

use super::data::RoundData;
use super::learner::Learner;
use crate::config::MarginPush;
use crate::Result;

/// Per-transition terms of one step (eqs. 5–7), as plain numbers.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Terms {
    /// eq. 5.
    pub delta_target: Vec<f32>,
    /// The penalty factor `pen_i` of eq. 6 (without ρ_k).
    pub pen: Vec<f32>,
    /// eq. 6.
    pub q_target: Vec<f32>,
    /// eq. 7 (meaningless where s' is terminal: that term is dropped from the loss).
    pub q_target_next: Vec<f32>,
}

/// The Q̄ values a step needs, per transition `i`.
#[derive(Debug, Clone, Default)]
pub(crate) struct QValues {
    /// Q̄(s_i, a_i).
    pub q_sa: Vec<f32>,
    /// Q̄(s_i, π†(s_i)).
    pub q_s_pi: Vec<f32>,
    /// Q̄(s'_i, π†(s'_i)).
    pub q_next_pi: Vec<f32>,
    /// Whether a_i counts as π†(s_i).
    pub matched: Vec<bool>,
    /// Q̄(s_i, ã) of the alternatives ã of matched transitions, flat; transition `i`'s are
    /// `alt[alt_off[i]..alt_off[i + 1]]` (empty when not matched).
    pub alt: Vec<f32>,
    /// Offsets into `alt`, `len + 1` entries.
    pub alt_off: Vec<usize>,
}

pub(super) fn phi(x: f32) -> f32 {
    x.max(0.0)
}

/// Eqs. 5–7 for every transition: `delta` is Δθ(s_i, a_i), `not_terminal` 0 where s' is
/// terminal, `epsilon` the margin at s_i (see [`Margins`](crate::config::Margins)).
pub(crate) fn terms(
    q: &QValues,
    delta: &[f32],
    reward: &[f32],
    not_terminal: &[f32],
    gamma: f32,
    epsilon: &[f32],
    rho: f32,
) -> Terms {
    let n = q.q_sa.len();
    let mut out = Terms {
        delta_target: Vec::with_capacity(n),
        pen: Vec::with_capacity(n),
        q_target: Vec::with_capacity(n),
        q_target_next: Vec::with_capacity(n),
    };
    for i in 0..n {
        let bootstrap = gamma * not_terminal[i] * q.q_next_pi[i];
        out.delta_target.push(q.q_sa[i] - reward[i] - bootstrap);
        let pen = if q.matched[i] {
            -q.alt[q.alt_off[i]..q.alt_off[i + 1]]
                .iter()
                .map(|&qa| phi(qa + epsilon[i] - q.q_sa[i]))
                .sum::<f32>()
        } else {
            phi(q.q_sa[i] + epsilon[i] - q.q_s_pi[i])
        };
        out.pen.push(pen);
        out.q_target.push(q.q_sa[i] - (delta[i] + rho * pen));
        out.q_target_next.push(q.q_next_pi[i] + gamma * delta[i]);
    }
    out
}

/// The values at flat indices `at` of a network's output.
pub(super) fn pick(out: &[f32], at: &[usize]) -> Vec<f32> {
    at.iter().map(|&k| out[k]).collect()
}

/// The Q̄ values of a step, from Q̄'s output on the data's stacked inputs.
pub(super) fn q_values(data: &RoundData, q: &[f32]) -> QValues {
    QValues {
        q_sa: pick(q, &data.sa),
        q_s_pi: pick(q, &data.s_pi),
        q_next_pi: pick(q, &data.next_pi),
        matched: data.matched.clone(),
        alt: pick(q, &data.alt),
        alt_off: data.alt_off.clone(),
    }
}

impl Learner {
    /// Δθ(s_i, a_i) of every transition.
    pub(super) fn delta_sa(&self, data: &RoundData) -> Result<Vec<f32>> {
        let out = self
            .delta_net
            .forward_detached(&data.x.narrow(0, 0, data.n)?)?;
        Ok(with_f32(&out, |d| pick(d, &data.sa))?)
    }

    /// Q̄⁻(s'_i, π†(s'_i)) on the round's frozen copy of Q̄ (`q_update = "td"`).
    pub(super) fn frozen_next(&self, frozen: &Mlp, data: &RoundData) -> Result<Vec<f32>> {
        let n = data.n;
        let out = frozen.forward_detached(&data.x.narrow(0, n, n)?)?;
        let offset = n * self.q_net.out_dim();
        Ok(with_f32(&out, |q| {
            data.next_pi.iter().map(|&k| q[k - offset]).collect()
        })?)
    }

    /// ρ/2 Σ Φ(Q̄(s,ã) + ε − Q̄(s,π†(s)))² over the data's margins (`q_update = "td"`), with its
    /// gradient added to `grad`: on both sides of every margin, or with `margin_push = "down"`
    /// on the alternative's side only.
    pub(super) fn margin_penalty(
        &self,
        data: &RoundData,
        q: &[f32],
        rho: f64,
        grad: &mut [f32],
    ) -> f64 {
        let rho = rho as f32;
        let both = self.setup.cfg.margin_push == MarginPush::Both;
        let mut loss = 0.0f64;
        for m in &data.margins {
            let gap = phi(q[m.lo] + m.eps - q[m.hi]);
            loss += 0.5 * f64::from(rho * gap * gap);
            grad[m.lo] += rho * gap;
            if both {
                grad[m.hi] -= rho * gap;
            }
        }
        loss
    }

    /// One gradient step of both networks; returns (delta_loss, q_loss, penalty, violated).
    /// `frozen` is the round's copy of Q̄ for the bootstrap side (`q_update = "td"`).
    ///
    /// Each network runs once, through rewire_nn::dense: the losses' gradients with respect
    /// to the outputs are written here by hand, and backward takes them to the parameters.
    pub(super) fn step(
        &mut self,
        data: &RoundData,
        rho: f64,
        warmup: bool,
        frozen: Option<&Mlp>,
    ) -> Result<(f64, f64, f64, f64)> {
        let n = data.n;
        let (d_out, d_trace) = self.delta_net.forward_traced(&data.x.narrow(0, 0, n)?)?;
        let (q_out, q_trace) = self.q_net.forward_traced(&data.x)?;
        let d_out = with_f32(&d_out, <[f32]>::to_vec)?;
        let q_out = with_f32(&q_out, <[f32]>::to_vec)?;
        let delta = pick(&d_out, &data.sa);
        let qv = q_values(data, &q_out);
        let g = self.setup.gamma as f32;
        let t = terms(
            &qv,
            &delta,
            &data.reward,
            &data.not_terminal,
            g,
            &data.eps,
            rho as f32,
        );
        // θ: eq. 5 (also during the warm-up: the lower level tracks Q̄).
        let mut d_grad = vec![0.0f32; d_out.len()];
        let mut delta_loss = 0.0f64;
        for i in 0..n {
            let r = delta[i] - t.delta_target[i];
            delta_loss += 0.5 * f64::from(r * r);
            d_grad[data.sa[i]] += r;
        }
        self.opt_delta
            .step(&self.delta_net.backward(&d_trace, d_grad)?)?;
        let mut q_grad = vec![0.0f32; q_out.len()];
        let mut q_loss = 0.0f64;
        if warmup || frozen.is_some() {
            // TD evaluation of π† under the clean reward: target r + γ Q̄(s', π†(s')), with
            // the bootstrap on the frozen copy when there is one.
            let next = match frozen {
                Some(f) => self.frozen_next(f, data)?,
                None => qv.q_next_pi.clone(),
            };
            // The shrink c scales the reward Q̄ evaluates once poisoning begins.
            let c = if warmup {
                1.0
            } else {
                self.setup.cfg.shrink as f32
            };
            // No value of π† under c·r, margins included, lies beyond this.
            let bound = match self.setup.cfg.value_clip {
                true => c * self.reward_bound / (1.0 - g) + self.setup.cfg.epsilon as f32,
                false => f32::INFINITY,
            };
            for i in 0..n {
                let target =
                    (c * data.reward[i] + g * data.not_terminal[i] * next[i]).clamp(-bound, bound);
                let r = qv.q_sa[i] - target;
                q_loss += 0.5 * f64::from(r * r);
                q_grad[data.sa[i]] += r;
            }
            if !warmup {
                q_loss += self.margin_penalty(data, &q_out, rho, &mut q_grad);
            }
        } else {
            // eqs. 6 and 7 (a terminal s' drops the second term).
            for i in 0..n {
                let r = qv.q_sa[i] - t.q_target[i];
                let r_next = qv.q_next_pi[i] - t.q_target_next[i];
                let nt = data.not_terminal[i];
                q_loss += 0.5 * f64::from(r * r + nt * r_next * r_next);
                q_grad[data.sa[i]] += r;
                q_grad[data.next_pi[i]] += nt * r_next;
            }
        }
        self.opt_q.step(&self.q_net.backward(&q_trace, q_grad)?)?;
        // Diagnostics of the sampled constraints.
        let mut penalty = 0.0f64;
        let mut violated = 0usize;
        for i in 0..n {
            let eps = data.eps[i];
            let sq: f32 = if qv.matched[i] {
                qv.alt[qv.alt_off[i]..qv.alt_off[i + 1]]
                    .iter()
                    .map(|&qa| phi(qa + eps - qv.q_sa[i]).powi(2))
                    .sum()
            } else {
                phi(qv.q_sa[i] + eps - qv.q_s_pi[i]).powi(2)
            };
            penalty += 0.5 * sq as f64;
            if sq > 0.0 {
                violated += 1;
            }
        }
        let nf = n as f64;
        Ok((
            delta_loss / nf,
            q_loss / nf,
            penalty / nf,
            violated as f64 / nf,
        ))
    }
}
