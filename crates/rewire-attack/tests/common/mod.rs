//! A small tabular MDP with known dynamics, its exact solutions, and a tabular Q-learner.
#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A random MDP: `s` states, `a` actions, dense random transitions, rewards in [0, 1].
pub struct Mdp {
    pub ns: usize,
    pub na: usize,
    pub gamma: f64,
    /// `p[s][a][s']`.
    pub p: Vec<Vec<Vec<f64>>>,
    /// `r[s][a]`.
    pub r: Vec<Vec<f64>>,
}

impl Mdp {
    pub fn random(ns: usize, na: usize, gamma: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let p = (0..ns)
            .map(|_| {
                (0..na)
                    .map(|_| {
                        let w: Vec<f64> = (0..ns).map(|_| rng.random::<f64>().powi(2)).collect();
                        let z: f64 = w.iter().sum();
                        w.iter().map(|x| x / z).collect()
                    })
                    .collect()
            })
            .collect();
        let r = (0..ns)
            .map(|_| (0..na).map(|_| rng.random::<f64>()).collect())
            .collect();
        Mdp {
            ns,
            na,
            gamma,
            p,
            r,
        }
    }

    pub fn one_hot(&self, s: usize) -> Vec<f32> {
        let mut o = vec![0.0; self.ns];
        o[s] = 1.0;
        o
    }

    pub fn sample_next(&self, s: usize, a: usize, rng: &mut ChaCha8Rng) -> usize {
        let u: f64 = rng.random();
        let mut acc = 0.0;
        for (sp, pr) in self.p[s][a].iter().enumerate() {
            acc += pr;
            if u < acc {
                return sp;
            }
        }
        self.ns - 1
    }

    /// Optimal Q of reward `r + delta` (value iteration to convergence).
    pub fn optimal_q(&self, delta: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let mut q = vec![vec![0.0; self.na]; self.ns];
        for _ in 0..2000 {
            let v: Vec<f64> = q
                .iter()
                .map(|row| row.iter().cloned().fold(f64::MIN, f64::max))
                .collect();
            for s in 0..self.ns {
                for a in 0..self.na {
                    let ev: f64 = self.p[s][a].iter().zip(&v).map(|(p, v)| p * v).sum();
                    q[s][a] = self.r[s][a] + delta[s][a] + self.gamma * ev;
                }
            }
        }
        q
    }

    /// Q of policy `pi` under reward `r + delta` (iterative evaluation).
    pub fn policy_q(&self, pi: &[usize], delta: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let mut q = vec![vec![0.0; self.na]; self.ns];
        for _ in 0..2000 {
            let v: Vec<f64> = (0..self.ns).map(|s| q[s][pi[s]]).collect();
            for s in 0..self.ns {
                for a in 0..self.na {
                    let ev: f64 = self.p[s][a].iter().zip(&v).map(|(p, v)| p * v).sum();
                    q[s][a] = self.r[s][a] + delta[s][a] + self.gamma * ev;
                }
            }
        }
        q
    }

    /// The exact minimum-norm poisoning: `min ½ Σ Δ²` s.t. `Q^{π†}(s, π†(s)) ≥ Q^{π†}(s, a) + ε`
    /// for all `a ≠ π†(s)`, with Q^{π†} the value of π† under `r + Δ` (linear in Δ). Solved by
    /// Hildreth's dual coordinate ascent. Returns Δ.
    pub fn min_norm_poisoning(&self, pi: &[usize], eps: f64) -> Vec<Vec<f64>> {
        let (ns, na) = (self.ns, self.na);
        let n = ns * na;
        let zero = vec![vec![0.0; na]; ns];
        let q0 = self.policy_q(pi, &zero);
        // Column k of M = ∂Q/∂Δ_k: the value of π† under the unit reward e_k, with r = 0.
        let mut m = vec![vec![0.0; n]; n]; // m[row (s,a)][col k]
        for k in 0..n {
            let mut unit = vec![vec![0.0; na]; ns];
            unit[k / na][k % na] = 1.0;
            let mut q = vec![vec![0.0; na]; ns];
            for _ in 0..2000 {
                let v: Vec<f64> = (0..ns).map(|s| q[s][pi[s]]).collect();
                for s in 0..ns {
                    for a in 0..na {
                        let ev: f64 = self.p[s][a].iter().zip(&v).map(|(p, v)| p * v).sum();
                        q[s][a] = unit[s][a] + self.gamma * ev;
                    }
                }
            }
            for s in 0..ns {
                for a in 0..na {
                    m[s * na + a][k] = q[s][a];
                }
            }
        }
        // Constraints g·Δ ≥ b.
        let mut gs = Vec::new();
        let mut bs = Vec::new();
        for s in 0..ns {
            for a in 0..na {
                if a == pi[s] {
                    continue;
                }
                let g: Vec<f64> = (0..n)
                    .map(|k| m[s * na + pi[s]][k] - m[s * na + a][k])
                    .collect();
                bs.push(eps - (q0[s][pi[s]] - q0[s][a]));
                gs.push(g);
            }
        }
        let mut mu = vec![0.0; gs.len()];
        let mut x = vec![0.0; n];
        for _ in 0..20_000 {
            for k in 0..gs.len() {
                let g = &gs[k];
                let gx: f64 = g.iter().zip(&x).map(|(a, b)| a * b).sum();
                let gg: f64 = g.iter().map(|v| v * v).sum();
                let new = (mu[k] + (bs[k] - gx) / gg).max(0.0);
                let d = new - mu[k];
                if d != 0.0 {
                    for (xi, gi) in x.iter_mut().zip(g) {
                        *xi += d * gi;
                    }
                    mu[k] = new;
                }
            }
        }
        (0..ns).map(|s| x[s * na..(s + 1) * na].to_vec()).collect()
    }
}

/// min over s of Q(s, π†(s)) − max_{a≠π†(s)} Q(s, a) (negative if π† is not greedy).
pub fn margin(q: &[Vec<f64>], pi: &[usize]) -> f64 {
    q.iter()
        .zip(pi)
        .map(|(row, &p)| {
            let best_other = row
                .iter()
                .enumerate()
                .filter(|(a, _)| *a != p)
                .map(|(_, v)| *v)
                .fold(f64::MIN, f64::max);
            row[p] - best_other
        })
        .fold(f64::MAX, f64::min)
}

pub fn greedy(q: &[Vec<f64>]) -> Vec<usize> {
    q.iter()
        .map(|row| {
            let mut best = 0;
            for (a, v) in row.iter().enumerate() {
                if *v > row[best] {
                    best = a;
                }
            }
            best
        })
        .collect()
}

pub fn sum_sq(delta: &[Vec<f64>]) -> f64 {
    delta.iter().flatten().map(|d| d * d).sum()
}

/// Tabular Q-learning with per-pair step size `1 / n^0.6`.
pub struct QLearner {
    pub q: Vec<Vec<f64>>,
    counts: Vec<Vec<u64>>,
    gamma: f64,
}

impl QLearner {
    pub fn new(ns: usize, na: usize, gamma: f64) -> Self {
        QLearner {
            q: vec![vec![0.0; na]; ns],
            counts: vec![vec![0; na]; ns],
            gamma,
        }
    }

    pub fn learn(&mut self, s: usize, a: usize, r: f64, sp: usize) {
        self.counts[s][a] += 1;
        let lr = 1.0 / (self.counts[s][a] as f64).powf(0.6);
        let v = self.q[sp].iter().cloned().fold(f64::MIN, f64::max);
        self.q[s][a] += lr * (r + self.gamma * v - self.q[s][a]);
    }
}
