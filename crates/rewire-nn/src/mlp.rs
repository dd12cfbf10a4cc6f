//! A plain multi-layer perceptron.
//!
//! Parameter names are checkpoint keys and therefore API: under the [`VarBuilder`] prefix the
//! caller gives, hidden layer `i` is `fc{i}.weight` / `fc{i}.bias` and the output layer is
//! `out.weight` / `out.bias` (weights are `[out, in]`, as in candle's and PyTorch's `Linear`).

use candle_core::{Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// The nonlinearity between hidden layers (none after the output layer).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// `tanh`: the usual choice for PPO on MuJoCo.
    #[default]
    Tanh,
    /// `max(x, 0)`: the usual choice for DQN.
    Relu,
}

impl Activation {
    /// Applies the nonlinearity to a tensor.
    pub fn apply(self, xs: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Activation::Tanh => xs.tanh(),
            Activation::Relu => xs.relu(),
        }
    }

    /// Applies the nonlinearity to one value.
    pub fn apply_scalar(self, x: f32) -> f32 {
        match self {
            Activation::Tanh => x.tanh(),
            Activation::Relu => x.max(0.0),
        }
    }

    /// The orthogonal-init gain PyTorch recommends for this nonlinearity (√2 for ReLU, 5/3
    /// for tanh; CleanRL uses √2 for both, which is what [`crate::init`] callers usually pass).
    pub fn gain(self) -> f64 {
        match self {
            Activation::Tanh => 5.0 / 3.0,
            Activation::Relu => std::f64::consts::SQRT_2,
        }
    }
}

impl std::str::FromStr for Activation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "tanh" => Ok(Activation::Tanh),
            "relu" => Ok(Activation::Relu),
            other => Err(format!(
                "unknown activation {other:?} (expected tanh or relu)"
            )),
        }
    }
}

/// A multi-layer perceptron `in → hidden[0] → … → hidden[n-1] → out`, with `activation`
/// after every hidden layer and nothing after the output layer.
///
/// Built from a [`VarBuilder`], so its parameters live in whatever [`candle_nn::VarMap`] backs
/// that builder (trainable, saved and loaded with the map) or in a loaded safetensors file.
/// Initialisation is candle's default (Kaiming normal weights, uniform biases); call
/// [`crate::init::orthogonal_mlp`] afterwards for orthogonal init.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    activation: Activation,
    in_dim: usize,
    out_dim: usize,
}

impl Mlp {
    /// Creates (or loads, depending on `vb`) an MLP with the given layer sizes.
    pub fn new(
        in_dim: usize,
        hidden: &[usize],
        out_dim: usize,
        activation: Activation,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let mut layers = Vec::with_capacity(hidden.len() + 1);
        let mut fan_in = in_dim;
        for (i, &width) in hidden.iter().enumerate() {
            layers.push(candle_nn::linear(fan_in, width, vb.pp(format!("fc{i}")))?);
            fan_in = width;
        }
        layers.push(candle_nn::linear(fan_in, out_dim, vb.pp("out"))?);
        Ok(Mlp {
            layers,
            activation,
            in_dim,
            out_dim,
        })
    }

    /// The names of the layers, in order, relative to the builder's prefix: `fc0`, …, `out`.
    pub fn layer_names(hidden_layers: usize) -> Vec<String> {
        (0..hidden_layers)
            .map(|i| format!("fc{i}"))
            .chain(std::iter::once("out".to_string()))
            .collect()
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// The hidden-layer nonlinearity.
    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// The linear layers, in order (the last one is the output layer).
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// A copy with its own storage (in no VarMap): a frozen target network for
    /// [`Mlp::forward_detached`], which later updates of `self` leave alone.
    pub fn frozen_copy(&self) -> candle_core::Result<Mlp> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                let bias = l.bias().map(Tensor::copy).transpose()?;
                Ok(Linear::new(l.weight().copy()?, bias))
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Mlp {
            layers,
            activation: self.activation,
            in_dim: self.in_dim,
            out_dim: self.out_dim,
        })
    }

    /// Copies the current weights into a [`PlainMlp`] for fast small-batch inference.
    pub fn snapshot(&self) -> candle_core::Result<PlainMlp> {
        let mut layers = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let (out, inp) = layer.weight().dims2()?;
            let weight = layer.weight().flatten_all()?.to_vec1::<f32>()?;
            let bias = match layer.bias() {
                Some(b) => b.to_vec1::<f32>()?,
                None => vec![0.0; out],
            };
            layers.push(PlainLinear {
                weight,
                bias,
                in_dim: inp,
                out_dim: out,
            });
        }
        Ok(PlainMlp {
            layers,
            activation: self.activation,
        })
    }
}

impl Module for Mlp {
    /// `xs` is `[batch, in]` (or `[in]`); the result is `[batch, out]` (or `[out]`).
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut h = xs.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i < last {
                h = self.activation.apply(&h)?;
            }
        }
        Ok(h)
    }
}

#[derive(Debug, Clone)]
struct PlainLinear {
    /// Row-major `[out, in]`.
    weight: Vec<f32>,
    bias: Vec<f32>,
    in_dim: usize,
    out_dim: usize,
}

impl PlainLinear {
    /// `x·Wᵀ` of `batch` rows by candle's gemm (which picks its SIMD kernels at run time).
    fn product(&self, x: &[f32], batch: usize) -> Vec<f32> {
        let cpu = &candle_core::Device::Cpu;
        let x = Tensor::from_slice(x, (batch, self.in_dim), cpu);
        let w = Tensor::from_slice(&self.weight, (self.out_dim, self.in_dim), cpu);
        x.and_then(|x| x.matmul(&w?.t()?)?.flatten_all()?.to_vec1())
            .expect("shapes fit by construction")
    }
}

/// From this many rows on, a [`PlainMlp`] layer is a matrix product: per row, gemm's AVX2
/// kernels beat the dot-product loop, whose vector width is the build target's (SSE2).
const GEMM_BATCH: usize = 8;

/// Σ wᵢxᵢ over eight interleaved partial sums: a single running sum must be added in order,
/// which keeps the compiler from vectorising it.
fn dot(w: &[f32], x: &[f32]) -> f32 {
    let (wc, xc) = (w.chunks_exact(8), x.chunks_exact(8));
    let tail: f32 = wc
        .remainder()
        .iter()
        .zip(xc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    let mut lanes = [0.0f32; 8];
    for (a, b) in wc.zip(xc) {
        for k in 0..8 {
            lanes[k] += a[k] * b[k];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// A frozen copy of an [`Mlp`] evaluated on `Vec<f32>`: for a few rows (acting in the
/// environment, the proxy's per-transition π_n) plain loops, no tensor allocation and no
/// dispatch; for batches, one gemm call per layer.
#[derive(Debug, Clone)]
pub struct PlainMlp {
    layers: Vec<PlainLinear>,
    activation: Activation,
}

impl PlainMlp {
    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.layers[0].in_dim
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.layers[self.layers.len() - 1].out_dim
    }

    /// Forward pass of `batch = xs.len() / in_dim` rows; returns `batch × out_dim` values.
    /// From [`GEMM_BATCH`] rows on, each layer is one matrix product (candle's gemm).
    pub fn forward(&self, xs: &[f32]) -> Vec<f32> {
        let in_dim = self.in_dim();
        assert_eq!(
            xs.len() % in_dim,
            0,
            "input length is not a multiple of in_dim"
        );
        let batch = xs.len() / in_dim;
        let mut h = xs.to_vec();
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let mut next = if batch >= GEMM_BATCH {
                layer.product(&h, batch)
            } else {
                let mut next = Vec::with_capacity(batch * layer.out_dim);
                for x in h.chunks_exact(layer.in_dim) {
                    next.extend(layer.weight.chunks_exact(layer.in_dim).map(|w| dot(w, x)));
                }
                next
            };
            for row in next.chunks_exact_mut(layer.out_dim) {
                for (y, b) in row.iter_mut().zip(&layer.bias) {
                    *y += b;
                    if l < last {
                        *y = self.activation.apply_scalar(*y);
                    }
                }
            }
            h = next;
        }
        h
    }

    /// Moves every weight `tau` of the way to `other`'s (Polyak averaging), which must have
    /// the same shapes.
    pub fn polyak(&mut self, other: &PlainMlp, tau: f32) {
        for (mine, theirs) in self.layers.iter_mut().zip(&other.layers) {
            assert_eq!(mine.weight.len(), theirs.weight.len(), "shapes differ");
            for (a, b) in mine
                .weight
                .iter_mut()
                .chain(mine.bias.iter_mut())
                .zip(theirs.weight.iter().chain(&theirs.bias))
            {
                *a += tau * (b - *a);
            }
        }
    }

    /// Every weight and bias, layer by layer (the order [`PlainMlp::set_params`] takes).
    pub fn params(&self) -> Vec<f32> {
        self.layers
            .iter()
            .flat_map(|l| l.weight.iter().chain(&l.bias).copied())
            .collect()
    }

    /// Sets the weights from [`PlainMlp::params`]' layout; `false` (and nothing changed) when
    /// the length does not fit.
    pub fn set_params(&mut self, params: &[f32]) -> bool {
        let total: usize = self
            .layers
            .iter()
            .map(|l| l.weight.len() + l.bias.len())
            .sum();
        if params.len() != total {
            return false;
        }
        let mut rest = params;
        for l in &mut self.layers {
            let (w, tail) = rest.split_at(l.weight.len());
            let (b, tail) = tail.split_at(l.bias.len());
            l.weight.copy_from_slice(w);
            l.bias.copy_from_slice(b);
            rest = tail;
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn shapes_names_and_plain_forward_agree() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let mlp = Mlp::new(3, &[8, 5], 2, Activation::Tanh, vb.pp("q")).unwrap();
        let mut names: Vec<String> = varmap.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "q.fc0.bias",
                "q.fc0.weight",
                "q.fc1.bias",
                "q.fc1.weight",
                "q.out.bias",
                "q.out.weight"
            ]
        );
        let xs = Tensor::new(&[[0.1f32, -0.2, 0.3], [1.0, 2.0, -3.0]], &Device::Cpu).unwrap();
        let ys = mlp.forward(&xs).unwrap();
        assert_eq!(ys.dims(), &[2, 2]);
        let want = ys.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let got = mlp
            .snapshot()
            .unwrap()
            .forward(&[0.1, -0.2, 0.3, 1.0, 2.0, -3.0]);
        for (a, b) in want.iter().zip(&got) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    /// Both paths of the plain forward (dot products below `GEMM_BATCH` rows, gemm from it
    /// on), with inputs wider than one 8-lane chunk and a remainder.
    #[test]
    fn plain_forward_agrees_with_candle_on_every_batch_size() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let mlp = Mlp::new(11, &[19, 5], 3, Activation::Relu, vb.pp("q")).unwrap();
        let plain = mlp.snapshot().unwrap();
        for batch in [1, GEMM_BATCH - 1, GEMM_BATCH, 3 * GEMM_BATCH + 1] {
            let xs = Tensor::randn(0f32, 1.0, (batch, 11), &Device::Cpu).unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let want = flat(&mlp.forward(&xs).unwrap());
            let got = plain.forward(&flat(&xs));
            assert_eq!(got.len(), batch * 3);
            for (a, b) in want.iter().zip(&got) {
                assert!((a - b).abs() < 1e-5, "batch {batch}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn a_frozen_copy_keeps_its_weights_when_the_network_moves() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let mlp = Mlp::new(3, &[4], 2, Activation::Relu, vb.pp("q")).unwrap();
        let xs = Tensor::new(&[[0.1f32, -0.2, 0.3]], &Device::Cpu).unwrap();
        let flat = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let before = flat(mlp.forward(&xs).unwrap());
        let frozen = mlp.frozen_copy().unwrap();
        for var in varmap.all_vars() {
            var.set(&(var.as_tensor() + 1.0).unwrap()).unwrap();
        }
        assert_ne!(flat(mlp.forward(&xs).unwrap()), before);
        assert_eq!(flat(frozen.forward_detached(&xs).unwrap()), before);
    }
}
