//! The optimiser glue: rewire-nn's SGD and Adam behind one type, with Adam's moments in the
//! snapshot.

use std::collections::HashMap;

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use rewire_nn::dense::ParamGrad;
use rewire_nn::optim::{Adam, AdamConfig, Sgd};

use crate::config::{BilevelConfig, Optimizer};
use crate::{Error, Result};

/// Snapshot tensor name prefixes of Adam's first and second moments.
pub(super) const ADAM_M: &str = "adam.m.";
pub(super) const ADAM_V: &str = "adam.v.";

/// rewire-nn's optimisers, on the gradients of [`rewire_nn::Mlp::backward`], with
/// `max_grad_norm` fused in.
pub(super) enum Opt {
    Sgd(Sgd),
    /// rewire-nn's Adam (the same update as candle's AdamW with weight decay 0): its moments
    /// can be read and restored, so that a snapshot continues exactly.
    Adam(Box<Adam>),
}

impl Opt {
    pub(super) fn new(cfg: &BilevelConfig, vars: Vec<Var>, lr: f64) -> Self {
        match cfg.optimizer {
            Optimizer::Sgd => Opt::Sgd(Sgd::new(vars, lr, cfg.max_grad_norm)),
            Optimizer::Adam => Opt::Adam(Box::new(Adam::new(
                vars,
                AdamConfig {
                    lr,
                    max_grad_norm: cfg.max_grad_norm,
                    ..AdamConfig::default()
                },
            ))),
        }
    }

    pub(super) fn step(&mut self, grads: &[ParamGrad]) -> Result<()> {
        match self {
            Opt::Sgd(o) => o.step_params(grads)?,
            Opt::Adam(o) => o.step_params(grads)?,
        };
        Ok(())
    }

    /// Snapshot: Adam's moments of `vars` as tensors named `adam.m.NAME` and `adam.v.NAME`,
    /// and its step count; nothing for SGD.
    pub(super) fn save(
        &self,
        vars: &VarMap,
        tensors: &mut Vec<(String, Tensor)>,
    ) -> Result<Option<i32>> {
        let Opt::Adam(adam) = self else {
            return Ok(None);
        };
        let data = vars.data().lock().expect("VarMap lock poisoned");
        for (name, var) in data.iter() {
            let (m, v) = adam
                .moments(var)
                .ok_or_else(|| Error::Snapshot(format!("{name} is not optimised")))?;
            for (prefix, values) in [(ADAM_M, m), (ADAM_V, v)] {
                let t = Tensor::from_slice(values, var.shape(), var.device())?;
                tensors.push((format!("{prefix}{name}"), t));
            }
        }
        Ok(Some(adam.step_count()))
    }

    /// Restore: the moments [`Opt::save`] wrote for `vars`. Fails without changing anything
    /// when one is missing or of the wrong shape.
    pub(super) fn load(
        &mut self,
        vars: &VarMap,
        tensors: &HashMap<String, Tensor>,
        step: i32,
    ) -> Result<()> {
        let Opt::Adam(adam) = self else {
            return Ok(());
        };
        let data = vars.data().lock().expect("VarMap lock poisoned");
        let mut moments = HashMap::new();
        for (name, var) in data.iter() {
            let mut pair = Vec::with_capacity(2);
            for prefix in [ADAM_M, ADAM_V] {
                let key = format!("{prefix}{name}");
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| Error::Snapshot(format!("missing Adam moment {key}")))?;
                if t.dims() != var.dims() {
                    return Err(Error::Snapshot(format!(
                        "Adam moment {key} has shape {:?}, the variable {:?}",
                        t.dims(),
                        var.dims()
                    )));
                }
                pair.push(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?);
            }
            let v = pair.pop().expect("two moments");
            let m = pair.pop().expect("two moments");
            moments.insert(var.as_tensor().id(), (m, v));
        }
        adam.set_state(step, |var| {
            moments
                .get(&var.as_tensor().id())
                .map(|(m, v)| (&m[..], &v[..]))
        })
        .map_err(|e| Error::Snapshot(e.to_string()))
    }
}
