//! Adam with global gradient-norm clipping fused in, on plain `Vec<f32>` state.
//!
//! Numerically the same update as candle's `AdamW` with `weight_decay = 0` (and as
//! `torch.optim.Adam`), preceded by `clip_grad_norm`; but where candle's optimiser runs about a
//! dozen tensor ops per parameter per step, this reads each gradient once, updates the moments
//! and the parameter in one loop and writes the parameter back once. For the small networks of
//! RL, where a training step is dominated by per-op overhead, that halves the step time.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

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
        let mut flat: Vec<Option<Vec<f32>>> = Vec::with_capacity(self.slots.len());
        let mut sq = 0.0f64;
        for slot in &self.slots {
            match grads.get(slot.var.as_tensor()) {
                Some(g) => {
                    let g = g
                        .flatten_all()?
                        .to_dtype(candle_core::DType::F32)?
                        .to_vec1::<f32>()?;
                    sq += g.iter().map(|x| (*x as f64) * (*x as f64)).sum::<f64>();
                    flat.push(Some(g));
                }
                None => flat.push(None),
            }
        }
        let norm = sq.sqrt();
        let scale = match self.config.max_grad_norm {
            Some(max) if norm > max => (max / (norm + 1e-6)) as f32,
            _ => 1.0,
        };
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
            let mut theta = slot.var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            for i in 0..theta.len() {
                let gi = g[i] * scale;
                slot.m[i] = b1 * slot.m[i] + (1.0 - b1) * gi;
                slot.v[i] = b2 * slot.v[i] + (1.0 - b2) * gi * gi;
                // θ −= lr · m̂ / (√v̂ + ε), with m̂ = m / bc1 and √v̂ = √v / √bc2.
                theta[i] -= step_size * slot.m[i] / (slot.v[i].sqrt() / bc2_sqrt + eps);
            }
            let shape = slot.var.shape().clone();
            slot.var
                .set(&Tensor::from_vec(theta, shape, slot.var.device())?)?;
        }
        Ok(norm)
    }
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
        let x = a
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let y = b
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (p, q) in x.iter().zip(&y) {
            assert!((p - q).abs() < 1e-5, "{x:?} vs {y:?}");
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
        let values = |var: &Var| {
            var.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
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
        assert_eq!(values(&a), values(&b));
        // A fresh optimiser on the same parameters takes other steps.
        let c = Var::from_tensor(&init).unwrap();
        let mut fresh = Adam::new(vec![c.clone()], config);
        for _ in 0..10 {
            step(&mut fresh, &c);
        }
        assert_ne!(values(&a), values(&c));
        // Moments of the wrong size or of no variable are refused, and change nothing.
        let short = [0.0f32; 3];
        assert!(restored.set_state(1, |_| Some((&short, &short))).is_err());
        assert!(restored.set_state(1, |_| None).is_err());
        assert_eq!(restored.step_count(), 10);
        assert!(ours.moments(&c).is_none());
    }
}
