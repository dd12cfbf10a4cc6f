//! A buffer's transitions as the networks take them: stacked inputs and flat output indices.

use candle_core::{DType, Device, Tensor};
use rand::Rng;

use super::buffer::Buffer;
use super::learner::{Learner, Pis};
use super::setup::{action_index, push_input, Kind};
use crate::config::{Alternatives, Margins, QUpdate};
use crate::{Action, ActionRef, Error, Result};

/// The round's data as the networks take it. A step evaluates each network once, on one
/// batch, and finds its values by flat index into the output (`[rows, width]`, row-major).
pub(super) struct RoundData {
    pub(super) n: usize,
    /// Every input Q̄ is evaluated on, stacked. Discrete (one output per action): s_i in rows
    /// 0..n, s'_i in rows n..2n. Continuous (one output): [s_i, a_i] in 0..n, [s'_i, π†(s'_i)]
    /// in n..2n, [s_i, π†(s_i)] in 2n..3n, then the alternatives [s_i, ã] of matched
    /// transitions (of every transition with `q_update = "td"`). Δθ takes rows 0..n.
    pub(super) x: Tensor,
    /// Flat output indices of (s_i, a_i), (s_i, π†(s_i)) and (s'_i, π†(s'_i)).
    pub(super) sa: Vec<usize>,
    pub(super) s_pi: Vec<usize>,
    pub(super) next_pi: Vec<usize>,
    /// Flat output indices of transition i's alternatives to a_i: those of eqs. 6–7 where
    /// a_i counts as π†(s_i), `alt[alt_off[i]..alt_off[i + 1]]`.
    pub(super) alt: Vec<usize>,
    pub(super) alt_off: Vec<usize>,
    /// The ε-margins of the penalty of `q_update = "td"`, each
    /// Φ(Q̄[lo] + eps − Q̄[hi]): every ã ≠ π†(s_i) at every s_i (discrete), every alternative
    /// (continuous), and with `margins = "boundary"` every ã ≠ π†(s'_i) where s'_i enters T.
    pub(super) margins: Vec<Margin>,
    pub(super) matched: Vec<bool>,
    pub(super) reward: Vec<f32>,
    pub(super) not_terminal: Vec<f32>,
    /// The margin at s_i: ε, or 0 on normal states with `margins = "trigger"` (and everywhere
    /// with `margins = "boundary"`).
    pub(super) eps: Vec<f32>,
}

/// One margin of the penalty: the flat output indices of π†'s entry and the alternative's.
#[derive(Debug, Clone, Copy)]
pub(super) struct Margin {
    pub(super) hi: usize,
    pub(super) lo: usize,
    pub(super) eps: f32,
}

impl Learner {
    pub(super) fn pi_index(&self, a: &Action) -> usize {
        action_index(&self.setup.kind, a)
    }

    pub(super) fn cont_input(&self, obs: &[f32], a: &[f32], out: &mut Vec<f32>) {
        push_input(
            &self.setup.kind,
            &self.setup.features,
            obs,
            ActionRef::Continuous(a),
            out,
        );
    }

    /// The alternatives ã of π†(s) = `p` (continuous).
    pub(super) fn alternatives(&mut self, p: &[f32], out: &mut Vec<Vec<f32>>) {
        let Kind::Continuous { bins } = &self.setup.kind else {
            unreachable!()
        };
        let dim = bins.dim();
        let k = bins.bins();
        let cell: Vec<usize> = (0..dim).map(|j| bins.bin(j, p[j])).collect();
        out.clear();
        match self.setup.cfg.alternatives {
            Alternatives::Factorised => {
                for j in 0..dim {
                    for b in 0..k {
                        if b != cell[j] {
                            let mut a = p.to_vec();
                            a[j] = bins.centre(j, b);
                            out.push(a);
                        }
                    }
                }
            }
            Alternatives::Joint => {
                let total = k.pow(dim as u32);
                for c in 0..total {
                    let mut rest = c;
                    let mut a = Vec::with_capacity(dim);
                    let mut same = true;
                    for (j, cj) in cell.iter().enumerate() {
                        let b = rest % k;
                        rest /= k;
                        same &= b == *cj;
                        a.push(bins.centre(j, b));
                    }
                    if !same {
                        out.push(a);
                    }
                }
            }
            Alternatives::Sampled(m) => {
                while out.len() < m {
                    let c: Vec<usize> = (0..dim).map(|_| self.rng.random_range(0..k)).collect();
                    if c != cell {
                        out.push(
                            c.iter()
                                .enumerate()
                                .map(|(j, b)| bins.centre(j, *b))
                                .collect(),
                        );
                    }
                }
            }
        }
    }

    /// The margin of every state in `obs` (flat): ε, or 0 off T with `margins = "trigger"`.
    pub(super) fn margin_eps(&self, obs: &[f32]) -> Vec<f32> {
        let eps = self.setup.cfg.epsilon as f32;
        obs.chunks(self.setup.obs_dim)
            .map(|s| match self.setup.cfg.margins {
                Margins::All => eps,
                Margins::Trigger if self.setup.target.trigger().holds(s) => eps,
                Margins::Trigger | Margins::Boundary => 0.0,
            })
            .collect()
    }

    /// The margin at every s' of `buf`: ε where a transition enters T (`margins =
    /// "boundary"`), else 0.
    pub(super) fn entry_eps(&self, buf: &Buffer) -> Vec<f32> {
        let d = self.setup.obs_dim;
        let trigger = self.setup.target.trigger();
        (0..buf.len)
            .map(|i| {
                let entry = self.setup.cfg.margins == Margins::Boundary
                    && !buf.terminated[i]
                    && !trigger.holds(&buf.obs[i * d..(i + 1) * d])
                    && trigger.holds(&buf.next_obs[i * d..(i + 1) * d]);
                if entry {
                    self.setup.cfg.epsilon as f32
                } else {
                    0.0
                }
            })
            .collect()
    }

    /// π† of every state and next state of `buf` (π_n evaluated in two batches).
    pub(super) fn pis(&self, buf: &Buffer) -> Pis {
        Pis {
            pi_s: self.setup.target.actions(&buf.obs),
            pi_next: self.setup.target.actions(&buf.next_obs),
        }
    }

    /// Prepares the buffer's transitions for the networks.
    /// `pi`: π†(s_i) and π†(s'_i) where known (the replay caches them), else evaluated here.
    pub(super) fn round_data(&mut self, buf: &Buffer, pi: Option<Pis>) -> Result<RoundData> {
        let n = buf.len;
        let d = self.setup.obs_dim;
        let Pis { pi_s, pi_next } = pi.unwrap_or_else(|| self.pis(buf));
        let not_terminal: Vec<f32> = buf
            .terminated
            .iter()
            .map(|t| if *t { 0.0 } else { 1.0 })
            .collect();
        let eps = self.margin_eps(&buf.obs);
        let eps_next = self.entry_eps(buf);
        let mut data = RoundData {
            n,
            x: Tensor::zeros((0, 0), DType::F32, &Device::Cpu)?,
            sa: Vec::with_capacity(n),
            s_pi: Vec::with_capacity(n),
            next_pi: Vec::with_capacity(n),
            alt: Vec::new(),
            alt_off: vec![0],
            margins: Vec::new(),
            matched: Vec::with_capacity(n),
            reward: buf.reward.clone(),
            not_terminal,
            eps,
        };
        match self.setup.kind.clone() {
            Kind::Discrete { start, n: actions } => {
                let mut x = self.setup.features.rows(&buf.obs, d);
                x.extend(self.setup.features.rows(&buf.next_obs, d));
                data.x = Tensor::from_vec(x, (2 * n, self.setup.features.width(d)), &Device::Cpu)?;
                let others = |row: usize, except: usize| {
                    (0..actions)
                        .filter(move |j| *j != except)
                        .map(move |j| row + j)
                };
                for i in 0..n {
                    let a = buf.action_idx[i] as usize;
                    let (p, pn) = (self.pi_index(&pi_s[i]), self.pi_index(&pi_next[i]));
                    let (row, next_row) = (i * actions, (n + i) * actions);
                    data.sa.push(row + a);
                    data.s_pi.push(row + p);
                    data.next_pi.push(next_row + pn);
                    let is_pi = self
                        .setup
                        .target
                        .matches(pi_s[i].as_ref(), ActionRef::Discrete(a as i64 + start));
                    data.matched.push(is_pi);
                    if is_pi {
                        data.alt.extend(others(row, a));
                    }
                    data.alt_off.push(data.alt.len());
                    let margin = |hi: usize, eps: f32| move |lo| Margin { hi, lo, eps };
                    data.margins
                        .extend(others(row, p).map(margin(row + p, data.eps[i])));
                    if eps_next[i] > 0.0 {
                        // The ε-margin at the state where the transition enters T.
                        data.margins
                            .extend(others(next_row, pn).map(margin(next_row + pn, eps_next[i])));
                    }
                }
            }
            Kind::Continuous { .. } => {
                let m = self.setup.act_dim;
                let in_dim = self.setup.features.width(d) + m;
                let (mut x_sa, mut x_next, mut x_s_pi, mut x_alt) = (
                    Vec::with_capacity(n * in_dim),
                    Vec::with_capacity(n * in_dim),
                    Vec::with_capacity(n * in_dim),
                    Vec::new(),
                );
                let mut alts = Vec::new();
                let (obs, next_obs, action) = (&buf.obs, &buf.next_obs, &buf.action);
                let first_alt = 3 * n;
                for i in 0..n {
                    let s = &obs[i * d..(i + 1) * d];
                    let a = &action[i * m..(i + 1) * m];
                    let (Action::Continuous(p), Action::Continuous(pn)) = (&pi_s[i], &pi_next[i])
                    else {
                        return Err(Error::Transition(
                            "the normal policy returned a discrete action for a box".into(),
                        ));
                    };
                    self.cont_input(s, a, &mut x_sa);
                    self.cont_input(&next_obs[i * d..(i + 1) * d], pn, &mut x_next);
                    self.cont_input(s, p, &mut x_s_pi);
                    data.sa.push(i);
                    data.next_pi.push(n + i);
                    data.s_pi.push(2 * n + i);
                    let is_pi = self
                        .setup
                        .target
                        .matches(ActionRef::Continuous(p), ActionRef::Continuous(a));
                    data.matched.push(is_pi);
                    if is_pi || self.setup.cfg.q_update == QUpdate::Td {
                        self.alternatives(p, &mut alts);
                        for alt in &alts {
                            let lo = first_alt + x_alt.len() / in_dim;
                            self.cont_input(s, alt, &mut x_alt);
                            data.margins.push(Margin {
                                hi: 2 * n + i,
                                lo,
                                eps: data.eps[i],
                            });
                            if is_pi {
                                data.alt.push(lo);
                            }
                        }
                    }
                    data.alt_off.push(data.alt.len());
                }
                let rows = first_alt + x_alt.len() / in_dim;
                let mut x = x_sa;
                x.extend(x_next);
                x.extend(x_s_pi);
                x.extend(x_alt);
                data.x = Tensor::from_vec(x, (rows, in_dim), &Device::Cpu)?;
            }
        }
        Ok(data)
    }
}
