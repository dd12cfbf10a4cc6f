//! Adam (and plain SGD) with global gradient-norm clipping fused in, on plain `Vec<f32>` state.
//!
//! Numerically the same update as candle's `AdamW` with `weight_decay = 0` (and as
//! `torch.optim.Adam`), preceded by `clip_grad_norm`; but where candle's optimiser runs about a
//! dozen tensor ops per parameter per step, this reads each gradient once, updates the moments
//! and the parameter in one loop and writes the parameter back once. For the small networks of
//! RL, where a training step is dominated by per-op overhead, that halves the step time.
//! Moments that decay into the subnormal range are flushed to zero ([`flush_denormal`]).

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

use crate::dense::{with_f32, ParamGrad};

/// Adam hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to √v̂.
    pub eps: f64,
    /// Global L2 gradient-norm clip (None: no clipping).
    pub max_grad_norm: Option<f64>,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            max_grad_norm: None,
        }
    }
}

/// Moments that do not fit the optimiser's variables.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("Adam state does not fit: {0}")]
pub struct MomentsError(pub String);

struct Slot {
    var: Var,
    m: Vec<f32>,
    v: Vec<f32>,
}

/// Adam over a fixed set of variables.
pub struct Adam {
    slots: Vec<Slot>,
    step: i32,
    /// Hyperparameters (the learning rate may be changed between steps).
    pub config: AdamConfig,
}

impl Adam {
    /// An optimiser of `vars` (non-float variables are skipped).
    pub fn new(vars: Vec<Var>, config: AdamConfig) -> Self {
        let slots = vars
            .into_iter()
            .filter(|v| v.dtype().is_float())
            .map(|var| {
                let n = var.elem_count();
                Slot {
                    var,
                    m: vec![0.0; n],
                    v: vec![0.0; n],
                }
            })
            .collect();
        Adam {
            slots,
            step: 0,
            config,
        }
    }

    /// Sets the learning rate.
    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// Steps taken so far (the bias corrections depend on it).
    pub fn step_count(&self) -> i32 {
        self.step
    }

    /// The first and second moments of `var` (flattened), or `None` if it is not optimised
    /// here. With [`Adam::set_state`], this is what a snapshot needs to continue exactly.
    pub fn moments(&self, var: &Var) -> Option<(&[f32], &[f32])> {
        self.slot(var).map(|slot| (&slot.m[..], &slot.v[..]))
    }

    /// Restores the step count and every variable's moments; `moments(var)` gives `(m, v)` of
    /// each optimised variable. Nothing changes unless every variable has moments of its size.
    pub fn set_state<'a>(
        &mut self,
        step: i32,
        mut moments: impl FnMut(&Var) -> Option<(&'a [f32], &'a [f32])>,
    ) -> Result<(), MomentsError> {
        if step < 0 {
            return Err(MomentsError(format!("negative step count {step}")));
        }
        let mut found = Vec::with_capacity(self.slots.len());
        for (i, slot) in self.slots.iter().enumerate() {
            let (m, v) = moments(&slot.var)
                .ok_or_else(|| MomentsError(format!("no moments for variable {i}")))?;
            let n = slot.m.len();
            if m.len() != n || v.len() != n {
                return Err(MomentsError(format!(
                    "variable {i} has {n} entries, its moments {} and {}",
                    m.len(),
                    v.len()
                )));
            }
            found.push((m, v));
        }
        for (slot, (m, v)) in self.slots.iter_mut().zip(found) {
            slot.m.copy_from_slice(m);
            slot.v.copy_from_slice(v);
        }
        self.step = step;
        Ok(())
    }

    fn slot(&self, var: &Var) -> Option<&Slot> {
        let id = var.as_tensor().id();
        self.slots.iter().find(|s| s.var.as_tensor().id() == id)
    }

    /// One step: clips the gradients of all variables to the global norm `max_grad_norm`, then
    /// applies Adam. Returns the gradient norm before clipping. Variables without a gradient are
    /// left alone (their moments do not decay, as in PyTorch).
    pub fn step(&mut self, grads: &GradStore) -> candle_core::Result<f64> {
        let flat = self
            .slots
            .iter()
            .map(|slot| {
                grads
                    .get(slot.var.as_tensor())
                    .map(|g| g.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>())
                    .transpose()
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        self.apply(flat.iter().map(Option::as_deref).collect())
    }

    /// [`Adam::step`] with gradients computed by hand ([`Mlp::backward`](crate::Mlp::backward)),
    /// matched to the variables by tensor.
    pub fn step_params(&mut self, grads: &[ParamGrad]) -> candle_core::Result<f64> {
        let flat = by_var(self.slots.iter().map(|s| &s.var), grads);
        self.apply(flat)
    }

    /// The clipped Adam update, with the flat gradient of each slot (`None`: no gradient).
    fn apply(&mut self, flat: Vec<Option<&[f32]>>) -> candle_core::Result<f64> {
        let (norm, scale) = clip_scale(&flat, self.config.max_grad_norm);
        self.step += 1;
        let c = self.config;
        let bc1 = 1.0 - c.beta1.powi(self.step);
        let bc2 = 1.0 - c.beta2.powi(self.step);
        let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
        let step_size = (c.lr / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        let eps = c.eps as f32;
        for (slot, g) in self.slots.iter_mut().zip(flat) {
            let Some(g) = g else { continue };
            let Slot { var, m, v } = slot;
            let theta = with_f32(var.as_tensor(), |theta| {
                theta
                    .iter()
                    .zip(g)
                    .zip(m.iter_mut().zip(v.iter_mut()))
                    .map(|((&t, &g), (m, v))| {
                        let g = g * scale;
                        *m = flush_denormal(b1 * *m + (1.0 - b1) * g);
                        *v = flush_denormal(b2 * *v + (1.0 - b2) * g * g);
                        // θ − lr · m̂ / (√v̂ + ε), with m̂ = m / bc1 and √v̂ = √v / √bc2.
                        t - step_size * *m / (v.sqrt() / bc2_sqrt + eps)
                    })
                    .collect::<Vec<f32>>()
            })?;
            let shape = var.shape().clone();
            var.set(&Tensor::from_vec(theta, shape, var.device())?)?;
        }
        Ok(norm)
    }
}

/// Plain SGD, `θ ← θ − lr·g`, with the same fused global-norm clip as [`Adam`]: candle's `SGD`
/// preceded by `clip_grad_norm`, on gradients computed by hand.
pub struct Sgd {
    vars: Vec<Var>,
    lr: f64,
    max_grad_norm: Option<f64>,
}

impl Sgd {
    /// An optimiser of `vars` with step `lr`, clipping to `max_grad_norm` (None: no clipping).
    pub fn new(vars: Vec<Var>, lr: f64, max_grad_norm: Option<f64>) -> Self {
        Sgd {
            vars,
            lr,
            max_grad_norm,
        }
    }

    /// One step on gradients matched to the variables by tensor; variables without one are
    /// left alone. Returns the gradient norm before clipping.
    pub fn step_params(&mut self, grads: &[ParamGrad]) -> candle_core::Result<f64> {
        let flat = by_var(self.vars.iter(), grads);
        let (norm, scale) = clip_scale(&flat, self.max_grad_norm);
        let step = self.lr as f32 * scale;
        for (var, g) in self.vars.iter().zip(flat) {
            let Some(g) = g else { continue };
            let theta = with_f32(var.as_tensor(), |theta| {
                theta
                    .iter()
                    .zip(g)
                    .map(|(&t, &g)| t - step * g)
                    .collect::<Vec<f32>>()
            })?;
            var.set(&Tensor::from_vec(theta, var.shape().clone(), var.device())?)?;
        }
        Ok(norm)
    }
}

/// The flat gradient of each variable, in order, from hand-computed gradients.
fn by_var<'a, 'g>(
    vars: impl Iterator<Item = &'a Var>,
    grads: &'g [ParamGrad],
) -> Vec<Option<&'g [f32]>> {
    vars.map(|var| {
        let id = var.as_tensor().id();
        grads
            .iter()
            .find(|g| g.param.id() == id)
            .map(|g| &g.grad[..])
    })
    .collect()
}

/// The global L2 norm of the gradients and the factor that clips it to `max_norm` (PyTorch's
/// `clip_grad_norm_`, with its 1e-6 so that a zero gradient stays finite).
fn clip_scale(flat: &[Option<&[f32]>], max_norm: Option<f64>) -> (f64, f32) {
    let norm = flat.iter().flatten().map(|g| sum_sq(g)).sum::<f64>().sqrt();
    let scale = match max_norm {
        Some(max) if norm > max => (max / (norm + 1e-6)) as f32,
        _ => 1.0,
    };
    (norm, scale)
}

/// `x`, or 0 when it is subnormal. The moments of a parameter whose gradient stays 0 (a dead
/// ReLU unit) decay geometrically into the subnormal range, where every x86 float operation on
/// them takes a microcode assist of ~100 cycles: in a 256-256 DQN that made the Adam loop over
/// half of the training CPU. What is flushed is below 1.2e-38, a step of under 1e-30 to θ.
fn flush_denormal(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE {
        0.0
    } else {
        x
    }
}

/// Σ x² in f64, over eight interleaved partial sums (which the compiler can vectorise).
fn sum_sq(xs: &[f32]) -> f64 {
    let chunks = xs.chunks_exact(8);
    let tail: f64 = chunks
        .remainder()
        .iter()
        .map(|&x| f64::from(x).powi(2))
        .sum();
    let mut lanes = [0.0f64; 8];
    for chunk in chunks {
        for (lane, &x) in lanes.iter_mut().zip(chunk) {
            *lane += f64::from(x) * f64::from(x);
        }
    }
    lanes.iter().sum::<f64>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::Optimizer;

    #[test]
    fn matches_candle_adamw_with_clipping() {
        let init = Tensor::new(&[[0.5f32, -1.0], [2.0, 0.1]], &Device::Cpu).unwrap();
        let a = Var::from_tensor(&init).unwrap();
        let b = Var::from_tensor(&init).unwrap();
        let mut ours = Adam::new(
            vec![a.clone()],
            AdamConfig {
                lr: 0.05,
                max_grad_norm: Some(0.5),
                ..Default::default()
            },
        );
        let mut theirs = candle_nn::AdamW::new(
            vec![b.clone()],
            candle_nn::ParamsAdamW {
                lr: 0.05,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let target = Tensor::new(&[[1.0f32, 1.0], [1.0, 1.0]], &Device::Cpu).unwrap();
        for _ in 0..20 {
            let loss_a = a
                .as_tensor()
                .sub(&target)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            ours.step(&loss_a.backward().unwrap()).unwrap();
            let loss_b = b
                .as_tensor()
                .sub(&target)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            let mut g = loss_b.backward().unwrap();
            crate::grad::clip_grad_norm(&mut g, std::slice::from_ref(&b), 0.5).unwrap();
            theirs.step(&g).unwrap();
        }
        assert_close(&a, &b, 1e-5);
    }

    #[test]
    fn sgd_matches_candle_sgd_with_clipping() {
        let init = Tensor::new(&[[0.5f32, -1.0], [2.0, 0.1]], &Device::Cpu).unwrap();
        let a = Var::from_tensor(&init).unwrap();
        let b = Var::from_tensor(&init).unwrap();
        let mut ours = Sgd::new(vec![a.clone()], 0.1, Some(0.5));
        let mut theirs = candle_nn::SGD::new(vec![b.clone()], 0.1).unwrap();
        let target = Tensor::new(&[[1.0f32, 1.0], [1.0, 1.0]], &Device::Cpu).unwrap();
        let loss = |v: &Var| v.as_tensor().sub(&target).unwrap().sqr().unwrap().sum_all();
        for _ in 0..5 {
            // ∂/∂θ Σ (θ − 1)² = 2(θ − 1).
            let grad = ((a.as_tensor() - &target).unwrap() * 2.0).unwrap();
            let grads = [ParamGrad {
                param: a.as_tensor().clone(),
                grad: grad.flatten_all().unwrap().to_vec1().unwrap(),
            }];
            let norm = ours.step_params(&grads).unwrap();
            let mut g = loss(&b).unwrap().backward().unwrap();
            let reference = crate::grad::clip_grad_norm(&mut g, std::slice::from_ref(&b), 0.5);
            assert!((norm - reference.unwrap()).abs() < 1e-5);
            theirs.step(&g).unwrap();
        }
        assert_close(&a, &b, 1e-6);
    }

    fn flat(var: &Var) -> Vec<f32> {
        var.as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    fn assert_close(a: &Var, b: &Var, tolerance: f32) {
        let (x, y) = (flat(a), flat(b));
        for (p, q) in x.iter().zip(&y) {
            assert!((p - q).abs() < tolerance, "{x:?} vs {y:?}");
        }
    }

    #[test]
    fn hand_computed_gradients_take_the_same_step() {
        use crate::{Activation, Mlp};
        use candle_core::{DType, Module};
        use candle_nn::{VarBuilder, VarMap};
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let mlp = Mlp::new(3, &[8], 2, Activation::Relu, vb).unwrap();
        let copies: Vec<Var> = varmap
            .all_vars()
            .iter()
            .map(|v| Var::from_tensor(v.as_tensor()).unwrap())
            .collect();
        let config = AdamConfig {
            lr: 0.01,
            max_grad_norm: Some(0.1),
            ..Default::default()
        };
        let mut by_store = Adam::new(varmap.all_vars(), config);
        let xs = Tensor::randn(0f32, 1.0, (5, 3), &Device::Cpu).unwrap();
        let ys = mlp.forward(&xs).unwrap().sum_all().unwrap();
        let store = ys.backward().unwrap();
        let (_, trace) = mlp.forward_traced(&xs).unwrap();
        let by_hand = mlp.backward(&trace, vec![1.0; 10]).unwrap();
        // The same gradients through both entry points, on two copies of the parameters.
        let originals = varmap.all_vars();
        let mapped: Vec<ParamGrad> = by_hand
            .iter()
            .map(|g| {
                let k = originals
                    .iter()
                    .position(|v| v.as_tensor().id() == g.param.id())
                    .unwrap();
                ParamGrad {
                    param: copies[k].as_tensor().clone(),
                    grad: g.grad.clone(),
                }
            })
            .collect();
        let mut by_params = Adam::new(copies.clone(), config);
        let n1 = by_store.step(&store).unwrap();
        let n2 = by_params.step_params(&mapped).unwrap();
        assert!((n1 - n2).abs() < 1e-5 * n1, "{n1} vs {n2}");
        for (a, b) in originals.iter().zip(&copies) {
            assert_close(a, b, 1e-6);
        }
    }

    #[test]
    fn a_restored_state_continues_bit_identically() {
        let init = Tensor::new(&[[0.5f32, -1.0], [2.0, 0.1]], &Device::Cpu).unwrap();
        let target = Tensor::new(&[[1.0f32, 1.0], [1.0, 1.0]], &Device::Cpu).unwrap();
        let config = AdamConfig {
            lr: 0.05,
            max_grad_norm: Some(0.5),
            ..Default::default()
        };
        let step = |opt: &mut Adam, var: &Var| {
            let loss = var.as_tensor().sub(&target).unwrap().sqr().unwrap();
            opt.step(&loss.sum_all().unwrap().backward().unwrap())
                .unwrap();
        };
        let a = Var::from_tensor(&init).unwrap();
        let mut ours = Adam::new(vec![a.clone()], config);
        for _ in 0..5 {
            step(&mut ours, &a);
        }
        let b = Var::from_tensor(a.as_tensor()).unwrap();
        let mut restored = Adam::new(vec![b.clone()], config);
        let (m, v) = ours.moments(&a).unwrap();
        restored
            .set_state(ours.step_count(), |var| {
                (var.as_tensor().id() == b.as_tensor().id()).then_some((m, v))
            })
            .unwrap();
        assert_eq!(restored.moments(&b), ours.moments(&a));
        for _ in 0..5 {
            step(&mut ours, &a);
            step(&mut restored, &b);
        }
        assert_eq!(flat(&a), flat(&b));
        // A fresh optimiser on the same parameters takes other steps.
        let c = Var::from_tensor(&init).unwrap();
        let mut fresh = Adam::new(vec![c.clone()], config);
        for _ in 0..10 {
            step(&mut fresh, &c);
        }
        assert_ne!(flat(&a), flat(&c));
        // Moments of the wrong size or of no variable are refused, and change nothing.
        let short = [0.0f32; 3];
        assert!(restored.set_state(1, |_| Some((&short, &short))).is_err());
        assert!(restored.set_state(1, |_| None).is_err());
        assert_eq!(restored.step_count(), 10);
        assert!(ours.moments(&c).is_none());
    }
}
