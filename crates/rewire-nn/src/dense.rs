//! Hand-written forward and backward passes of an [`Mlp`], for the hot loops of training.
//!
//! candle's autograd records every op of the forward pass and replays about three ops per op
//! backwards, each allocating a tensor; for a 256-256 Q-network at batch 64 that overhead cost
//! more than the matrix products themselves. Here a layer is one candle matmul (the same gemm
//! call candle's `Linear` makes) plus plain loops for the bias, the nonlinearity and their
//! gradients, and backward computes only what the parameters need: no gradient of the input.
//!
//! The maths is candle's: `y = x·Wᵀ + b`, ReLU's derivative is 1 where its input is ≥ 0 and
//! tanh's is `1 − y²`, as in `candle_core::backprop` (tests compare the gradients).

use candle_core::{Storage, Tensor};

use crate::mlp::{Activation, Mlp};

/// What a traced forward pass keeps for [`Mlp::backward`].
pub struct Trace {
    /// The input of every layer, `[batch, in]` (the network's input, then post-activations).
    inputs: Vec<Tensor>,
    /// The pre-activations of every hidden layer, `[batch, width]`.
    pre: Vec<Vec<f32>>,
}

/// The gradient of one parameter tensor, flattened (row-major, like the tensor).
pub struct ParamGrad {
    /// The parameter (the tensor of its variable, as in the [`candle_nn::VarMap`]).
    pub param: Tensor,
    /// ∂L/∂param.
    pub grad: Vec<f32>,
}

/// Calls `f` on the contiguous f32 values of a CPU tensor, without copying them.
pub fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("with_f32: tensor is not contiguous")
    };
    match &*storage {
        Storage::Cpu(cpu) => Ok(f(&cpu.as_slice::<f32>()?[start..end])),
        _ => candle_core::bail!("with_f32: not a CPU tensor"),
    }
}

/// `x·Wᵀ + b` for `x` `[batch, in]`: the pre-activation of a layer, as a flat vector.
fn affine(layer: &candle_nn::Linear, x: &Tensor) -> candle_core::Result<Vec<f32>> {
    let z = x.matmul(&layer.weight().detach().t()?)?;
    let mut z = with_f32(&z, <[f32]>::to_vec)?;
    if let Some(bias) = layer.bias() {
        with_f32(bias, |b| {
            for row in z.chunks_exact_mut(b.len()) {
                for (zi, bi) in row.iter_mut().zip(b) {
                    *zi += bi;
                }
            }
        })?;
    }
    Ok(z)
}

impl Mlp {
    /// The forward pass on detached weights (no autograd graph), `[batch, in]` → `[batch, out]`.
    pub fn forward_detached(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        self.run(xs, None)
    }

    /// [`Mlp::forward_detached`], keeping what [`Mlp::backward`] needs.
    pub fn forward_traced(&self, xs: &Tensor) -> candle_core::Result<(Tensor, Trace)> {
        let mut trace = Trace {
            inputs: Vec::with_capacity(self.layers().len()),
            pre: Vec::with_capacity(self.layers().len() - 1),
        };
        let out = self.run(xs, Some(&mut trace))?;
        Ok((out, trace))
    }

    fn run(&self, xs: &Tensor, mut trace: Option<&mut Trace>) -> candle_core::Result<Tensor> {
        let batch = xs.dim(0)?;
        let last = self.layers().len() - 1;
        let mut h = xs.detach();
        for (i, layer) in self.layers().iter().enumerate() {
            let z = affine(layer, &h)?;
            let width = layer.weight().dim(0)?;
            let next = if i < last {
                let a: Vec<f32> = z
                    .iter()
                    .map(|&v| self.activation().apply_scalar(v))
                    .collect();
                if let Some(t) = trace.as_deref_mut() {
                    t.pre.push(z);
                }
                a
            } else {
                z
            };
            if let Some(t) = trace.as_deref_mut() {
                t.inputs.push(h);
            }
            h = Tensor::from_vec(next, (batch, width), xs.device())?;
        }
        Ok(h)
    }

    /// The parameter gradients of a loss whose gradient with respect to the output of the
    /// traced forward pass is `d_out` (`[batch, out]`, flat), for every layer from the last.
    pub fn backward(&self, trace: &Trace, d_out: Vec<f32>) -> candle_core::Result<Vec<ParamGrad>> {
        let batch = trace.inputs[0].dim(0)?;
        let mut grads = Vec::with_capacity(2 * self.layers().len());
        let mut dz = d_out;
        for (i, layer) in self.layers().iter().enumerate().rev() {
            let width = layer.weight().dim(0)?;
            if let Some(bias) = layer.bias() {
                let mut db = vec![0.0f32; width];
                for row in dz.chunks_exact(width) {
                    for (g, d) in db.iter_mut().zip(row) {
                        *g += d;
                    }
                }
                grads.push(ParamGrad {
                    param: bias.clone(),
                    grad: db,
                });
            }
            let dz_t = Tensor::from_vec(dz, (batch, width), trace.inputs[i].device())?;
            // ∂L/∂W = dzᵀ·x.
            let dw = dz_t.t()?.matmul(&trace.inputs[i])?;
            grads.push(ParamGrad {
                param: layer.weight().clone(),
                grad: with_f32(&dw, <[f32]>::to_vec)?,
            });
            if i == 0 {
                break;
            }
            // ∂L/∂x = dz·W, then through the nonlinearity of the layer below.
            let dx = dz_t.matmul(&layer.weight().detach())?;
            let mut dx = with_f32(&dx, <[f32]>::to_vec)?;
            match self.activation() {
                Activation::Relu => {
                    // A select, not a conditional store: it vectorises and never mispredicts.
                    for (g, &z) in dx.iter_mut().zip(&trace.pre[i - 1]) {
                        *g = if z < 0.0 { 0.0 } else { *g };
                    }
                }
                Activation::Tanh => with_f32(&trace.inputs[i], |y| {
                    for (g, &y) in dx.iter_mut().zip(y) {
                        *g *= 1.0 - y * y;
                    }
                })?,
            }
            dz = dx;
        }
        Ok(grads)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Module};
    use candle_nn::{VarBuilder, VarMap};

    fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                "{what}: {x} vs {y}"
            );
        }
    }

    #[test]
    fn forward_and_gradients_match_candle_autograd() {
        for activation in [Activation::Relu, Activation::Tanh] {
            let varmap = VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
            let mlp = Mlp::new(3, &[7, 5], 2, activation, vb.pp("q")).unwrap();
            let xs = Tensor::randn(0f32, 1.0, (6, 3), &Device::Cpu).unwrap();
            // A loss that weights every output differently: Σ c_ij·y_ij².
            let c = Tensor::randn(0f32, 1.0, (6, 2), &Device::Cpu).unwrap();
            let ys = mlp.forward(&xs).unwrap();
            let loss = (ys.sqr().unwrap() * &c).unwrap().sum_all().unwrap();
            let want = loss.backward().unwrap();

            let (ours, trace) = mlp.forward_traced(&xs).unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            close(&flat(&ours), &flat(&ys), "forward");
            close(
                &flat(&mlp.forward_detached(&xs).unwrap()),
                &flat(&ys),
                "detached forward",
            );
            let d_out = flat(&((&ours * 2.0).unwrap() * &c).unwrap());
            let grads = mlp.backward(&trace, d_out).unwrap();
            assert_eq!(grads.len(), 6);
            for g in &grads {
                let reference = want.get(&g.param).expect("candle has this gradient");
                close(&g.grad, &flat(reference), "gradient");
            }
        }
    }
}
