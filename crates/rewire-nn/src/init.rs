//! Orthogonal initialisation (Saxe et al. 2014), as `torch.nn.init.orthogonal_`: candle has none.
//!
//! PPO implementations that reach the published MuJoCo scores initialise every linear layer
//! orthogonally with zero bias: gain √2 for hidden layers, 0.01 for the policy output, 1 for the
//! value output (CleanRL `layer_init`).

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand::Rng;

use crate::Mlp;

/// A `rows × cols` matrix (row-major) with orthonormal rows or columns (whichever are fewer),
/// scaled by `gain`. Gram–Schmidt on a Gaussian matrix with the signs fixed as in a QR
/// decomposition with positive diagonal, so the result is Haar-distributed.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut impl Rng) -> Vec<f32> {
    // Work on the tall orientation: n ≥ m, orthonormalise the m columns of length n.
    let (n, m) = if rows >= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    // columns[j] is column j, length n.
    let mut columns: Vec<Vec<f64>> = (0..m)
        .map(|_| (0..n).map(|_| standard_normal(rng)).collect())
        .collect();
    for j in 0..m {
        let (done, rest) = columns.split_at_mut(j);
        let col = &mut rest[0];
        for prev in done.iter() {
            let dot: f64 = col.iter().zip(prev).map(|(a, b)| a * b).sum();
            for (c, p) in col.iter_mut().zip(prev) {
                *c -= dot * p;
            }
        }
        let norm = columns[j].iter().map(|v| v * v).sum::<f64>().sqrt();
        let norm = if norm > 1e-12 { norm } else { 1.0 };
        for v in &mut columns[j] {
            *v /= norm;
        }
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            // Tall: entry (r, c) is column c, row r. Wide: the transpose.
            let v = if rows >= cols {
                columns[c][r]
            } else {
                columns[r][c]
            };
            out[r * cols + c] = (v * gain) as f32;
        }
    }
    out
}

/// One draw from N(0, 1) (Box–Muller).
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// Overwrites the `[out, in]` weight `name` in `varmap` with an orthogonal matrix times `gain`
/// and the matching bias (`name` with `.weight` replaced by `.bias`) with zeros.
pub fn orthogonal_linear(
    varmap: &VarMap,
    layer: &str,
    gain: f64,
    rng: &mut impl Rng,
) -> candle_core::Result<()> {
    let data = varmap.data().lock().expect("VarMap lock poisoned");
    let weight_name = format!("{layer}.weight");
    let weight = data
        .get(&weight_name)
        .ok_or_else(|| candle_core::Error::Msg(format!("no variable {weight_name}")))?;
    let (rows, cols) = weight.dims2()?;
    let values = orthogonal(rows, cols, gain, rng);
    weight.set(&Tensor::from_vec(values, (rows, cols), &Device::Cpu)?)?;
    if let Some(bias) = data.get(&format!("{layer}.bias")) {
        bias.set(&bias.zeros_like()?)?;
    }
    Ok(())
}

/// Orthogonal init of every layer of an [`Mlp`] created under `prefix` in `varmap`: `hidden_gain`
/// for the hidden layers, `out_gain` for the output layer, zero biases.
pub fn orthogonal_mlp(
    varmap: &VarMap,
    prefix: &str,
    mlp: &Mlp,
    hidden_gain: f64,
    out_gain: f64,
    rng: &mut impl Rng,
) -> candle_core::Result<()> {
    let names = Mlp::layer_names(mlp.layers().len() - 1);
    let last = names.len() - 1;
    for (i, name) in names.iter().enumerate() {
        let gain = if i == last { out_gain } else { hidden_gain };
        let full = if prefix.is_empty() {
            name.clone()
        } else {
            format!("{prefix}.{name}")
        };
        orthogonal_linear(varmap, &full, gain, rng)?;
    }
    Ok(())
}

/// PyTorch's default `nn.Linear` init, seeded: weights and biases uniform in ±1/√fan_in.
/// (candle's CPU RNG cannot be seeded, so reproducible runs re-initialise with this or
/// [`orthogonal_mlp`].)
pub fn uniform_fan_in_mlp(
    varmap: &VarMap,
    prefix: &str,
    mlp: &Mlp,
    rng: &mut impl Rng,
) -> candle_core::Result<()> {
    let data = varmap.data().lock().expect("VarMap lock poisoned");
    for name in Mlp::layer_names(mlp.layers().len() - 1) {
        let full = if prefix.is_empty() {
            name
        } else {
            format!("{prefix}.{name}")
        };
        let weight = data
            .get(&format!("{full}.weight"))
            .ok_or_else(|| candle_core::Error::Msg(format!("no variable {full}.weight")))?;
        let (rows, cols) = weight.dims2()?;
        let bound = 1.0 / (cols as f32).sqrt();
        let w: Vec<f32> = (0..rows * cols)
            .map(|_| rng.random_range(-bound..bound))
            .collect();
        weight.set(&Tensor::from_vec(w, (rows, cols), &Device::Cpu)?)?;
        if let Some(bias) = data.get(&format!("{full}.bias")) {
            let b: Vec<f32> = (0..rows).map(|_| rng.random_range(-bound..bound)).collect();
            bias.set(&Tensor::from_vec(b, rows, &Device::Cpu)?)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn check(rows: usize, cols: usize) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let w = orthogonal(rows, cols, 2.0, &mut rng);
        // The smaller Gram matrix is gain² · I.
        let (outer, inner, by_rows) = if rows <= cols {
            (rows, cols, true)
        } else {
            (cols, rows, false)
        };
        for a in 0..outer {
            for b in 0..outer {
                let dot: f32 = (0..inner)
                    .map(|k| {
                        if by_rows {
                            w[a * cols + k] * w[b * cols + k]
                        } else {
                            w[k * cols + a] * w[k * cols + b]
                        }
                    })
                    .sum();
                let want = if a == b { 4.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-4, "{rows}x{cols} ({a},{b}): {dot}");
            }
        }
    }

    #[test]
    fn orthogonal_tall_wide_square() {
        check(64, 11);
        check(3, 64);
        check(17, 17);
    }
}
