//! Global gradient-norm clipping, as `torch.nn.utils.clip_grad_norm_`: candle has none.

use candle_core::backprop::GradStore;
use candle_core::Var;

/// Scales the gradients of `vars` in `grads` so that their global L2 norm is at most
/// `max_norm`, and returns the norm before clipping. Gradients of other tensors are untouched;
/// variables without a gradient count as zero.
pub fn clip_grad_norm(
    grads: &mut GradStore,
    vars: &[Var],
    max_norm: f64,
) -> candle_core::Result<f64> {
    let norm = grad_norm(grads, vars)?;
    if norm > max_norm {
        // The same 1e-6 as PyTorch, so a zero gradient stays finite.
        let scale = max_norm / (norm + 1e-6);
        for var in vars {
            if let Some(g) = grads.remove(var.as_tensor()) {
                grads.insert(var.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// The global L2 norm of the gradients of `vars`.
pub fn grad_norm(grads: &GradStore, vars: &[Var]) -> candle_core::Result<f64> {
    let mut sum = 0.0f64;
    for var in vars {
        if let Some(g) = grads.get(var.as_tensor()) {
            sum += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    Ok(sum.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn clips_to_max_norm_and_reports_the_original() {
        let a = Var::from_tensor(&Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[3.0f32], &Device::Cpu).unwrap()).unwrap();
        // loss = 3·Σa + 4·Σb → grads (3, 3), (4): norm √(9+9+16) = √34.
        let loss = ((a.as_tensor().sum_all().unwrap() * 3.0).unwrap()
            + (b.as_tensor().sum_all().unwrap() * 4.0).unwrap())
        .unwrap();
        let mut grads = loss.backward().unwrap();
        let vars = [a.clone(), b.clone()];
        let norm = clip_grad_norm(&mut grads, &vars, 1.0).unwrap();
        assert!((norm - 34f64.sqrt()).abs() < 1e-5);
        let after = grad_norm(&grads, &vars).unwrap();
        assert!((after - 1.0).abs() < 1e-4, "{after}");
        let ga = grads.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!((ga[0] / ga[1] - 1.0).abs() < 1e-6);
        // Below the threshold nothing changes.
        let norm2 = clip_grad_norm(&mut grads, &vars, 10.0).unwrap();
        assert!((norm2 - after).abs() < 1e-9);
    }
}
