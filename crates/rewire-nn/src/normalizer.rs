//! Running mean/variance (Chan et al. parallel update, as stable-baselines3's `RunningMeanStd`)
//! and the observation normaliser built on it.

use serde::{Deserialize, Serialize};

/// Running mean and (population) variance of vectors of a fixed width.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    /// Per-entry mean.
    pub mean: Vec<f64>,
    /// Per-entry variance.
    pub var: Vec<f64>,
    /// Number of vectors seen (starts at a tiny positive value, as in SB3, so the first update
    /// is well defined).
    pub count: f64,
}

impl RunningMeanStd {
    /// Zero mean, unit variance, count 1e-4.
    pub fn new(dim: usize) -> Self {
        RunningMeanStd {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    /// Width of the vectors.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Adds a batch of `batch.len() / dim` vectors (row-major).
    pub fn update(&mut self, batch: &[f32]) {
        let dim = self.dim();
        assert_eq!(
            batch.len() % dim,
            0,
            "batch length is not a multiple of dim"
        );
        let n = batch.len() / dim;
        if n == 0 {
            return;
        }
        let nf = n as f64;
        for j in 0..dim {
            let mut mean = 0.0;
            for i in 0..n {
                mean += batch[i * dim + j] as f64;
            }
            mean /= nf;
            let mut var = 0.0;
            for i in 0..n {
                let d = batch[i * dim + j] as f64 - mean;
                var += d * d;
            }
            var /= nf;
            let delta = mean - self.mean[j];
            let total = self.count + nf;
            let m2 = self.var[j] * self.count + var * nf + delta * delta * self.count * nf / total;
            self.mean[j] += delta * nf / total;
            self.var[j] = m2 / total;
        }
        self.count += nf;
    }
}

/// Observation normaliser: `clip((x − mean) / √(var + ε), −clip, clip)` with running
/// statistics. Training updates the statistics; evaluation and the proxy's π_n only read them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningNormalizer {
    /// The running statistics.
    pub stats: RunningMeanStd,
    /// Normalised values are clipped to `[-clip, clip]` (SB3 VecNormalize: 10).
    pub clip: f64,
    /// Added to the variance before the square root (SB3: 1e-8).
    pub epsilon: f64,
}

impl RunningNormalizer {
    /// A normaliser of `dim`-wide vectors with the given clip and ε = 1e-8.
    pub fn new(dim: usize, clip: f64) -> Self {
        RunningNormalizer {
            stats: RunningMeanStd::new(dim),
            clip,
            epsilon: 1e-8,
        }
    }

    /// Width of the vectors.
    pub fn dim(&self) -> usize {
        self.stats.dim()
    }

    /// Adds a batch of raw vectors to the statistics.
    pub fn update(&mut self, batch: &[f32]) {
        self.stats.update(batch);
    }

    /// Normalises a batch of raw vectors in place.
    pub fn normalize_in_place(&self, batch: &mut [f32]) {
        let dim = self.dim();
        for (k, x) in batch.iter_mut().enumerate() {
            let j = k % dim;
            let z = (*x as f64 - self.stats.mean[j]) / (self.stats.var[j] + self.epsilon).sqrt();
            *x = z.clamp(-self.clip, self.clip) as f32;
        }
    }

    /// Normalises a batch of raw vectors.
    pub fn normalize(&self, batch: &[f32]) -> Vec<f32> {
        let mut out = batch.to_vec();
        self.normalize_in_place(&mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_stats_match_the_batch_formula() {
        let data: Vec<f32> = (0..40)
            .map(|i| ((i * 7919) % 23) as f32 * 0.5 - 3.0)
            .collect();
        let mut rms = RunningMeanStd::new(2);
        for chunk in data.chunks(6) {
            rms.update(chunk);
        }
        for j in 0..2 {
            let col: Vec<f64> = data.iter().skip(j).step_by(2).map(|&v| v as f64).collect();
            let mean = col.iter().sum::<f64>() / col.len() as f64;
            let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / col.len() as f64;
            assert!(
                (rms.mean[j] - mean).abs() < 1e-3,
                "{} {}",
                rms.mean[j],
                mean
            );
            assert!((rms.var[j] - var).abs() < 1e-3, "{} {}", rms.var[j], var);
        }
    }

    #[test]
    fn normalises_and_clips() {
        let mut n = RunningNormalizer::new(1, 2.0);
        n.update(&[1.0, 3.0, 1.0, 3.0]);
        let z = n.normalize(&[2.0, 3.0, 100.0]);
        assert!(z[0].abs() < 1e-3);
        assert!((z[1] - 1.0).abs() < 1e-3);
        assert_eq!(z[2], 2.0);
    }
}
