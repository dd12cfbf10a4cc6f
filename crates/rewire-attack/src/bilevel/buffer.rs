//! The round buffer and the replay: transitions stored flat, in a ring.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};

use crate::{ActionRef, Error, Result, TransitionRef};

/// Snapshot tensor name prefix of the replay.
pub(super) const REPLAY: &str = "replay.";

/// The round's transitions, stored flat. Bounded by `round_len`: when full, new transitions
/// overwrite the oldest (counted in [`crate::Stats::dropped`]).
#[derive(Debug, Clone, Default)]
pub(super) struct Buffer {
    pub(super) cap: usize,
    pub(super) len: usize,
    pub(super) head: usize,
    pub(super) obs: Vec<f32>,
    pub(super) next_obs: Vec<f32>,
    /// Discrete: the 0-based action index; continuous: unused.
    pub(super) action_idx: Vec<u32>,
    /// Continuous: the raw action (`act_dim` per transition).
    pub(super) action: Vec<f32>,
    pub(super) reward: Vec<f32>,
    pub(super) terminated: Vec<bool>,
}

impl Buffer {
    pub(super) fn new(cap: usize, obs_dim: usize, act_dim: usize) -> Self {
        Buffer {
            cap,
            obs: Vec::with_capacity(cap * obs_dim),
            next_obs: Vec::with_capacity(cap * obs_dim),
            action_idx: Vec::with_capacity(cap),
            action: Vec::with_capacity(cap * act_dim),
            reward: Vec::with_capacity(cap),
            terminated: Vec::with_capacity(cap),
            ..Buffer::default()
        }
    }

    pub(super) fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
        self.obs.clear();
        self.next_obs.clear();
        self.action_idx.clear();
        self.action.clear();
        self.reward.clear();
        self.terminated.clear();
    }

    /// Stores a transition; returns whether one was overwritten.
    pub(super) fn push(
        &mut self,
        t: &TransitionRef<'_>,
        idx: Option<usize>,
        obs_dim: usize,
        act_dim: usize,
    ) -> bool {
        let cont: &[f32] = match t.action {
            ActionRef::Continuous(v) => v,
            ActionRef::Discrete(_) => &[],
        };
        if self.len < self.cap {
            self.obs.extend_from_slice(t.obs);
            self.next_obs.extend_from_slice(t.next_obs);
            self.action_idx.push(idx.unwrap_or(0) as u32);
            self.action.extend_from_slice(cont);
            self.reward.push(t.reward as f32);
            self.terminated.push(t.terminated);
            self.len += 1;
            false
        } else {
            let i = self.head;
            self.obs[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(t.obs);
            self.next_obs[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(t.next_obs);
            self.action_idx[i] = idx.unwrap_or(0) as u32;
            self.action[i * act_dim..(i + 1) * act_dim].copy_from_slice(cont);
            self.reward[i] = t.reward as f32;
            self.terminated[i] = t.terminated;
            self.head = (self.head + 1) % self.cap;
            true
        }
    }

    /// Stores row `i` of `src` (used to fill the replay and to draw minibatches).
    pub(super) fn push_row(
        &mut self,
        src: &Buffer,
        i: usize,
        obs_dim: usize,
        act_dim: usize,
    ) -> bool {
        let obs = &src.obs[i * obs_dim..(i + 1) * obs_dim];
        let next_obs = &src.next_obs[i * obs_dim..(i + 1) * obs_dim];
        let cont = &src.action[i * act_dim..(i + 1) * act_dim];
        let action = if act_dim > 0 {
            ActionRef::Continuous(cont)
        } else {
            ActionRef::Discrete(0)
        };
        let t = TransitionRef {
            obs,
            action,
            reward: src.reward[i] as f64,
            next_obs,
            terminated: src.terminated[i],
            truncated: false,
        };
        self.push(&t, Some(src.action_idx[i] as usize), obs_dim, act_dim)
    }

    /// The contents as snapshot tensors named `replay.*` (rows in storage order).
    pub(super) fn save(
        &self,
        obs_dim: usize,
        act_dim: usize,
        tensors: &mut Vec<(String, Tensor)>,
    ) -> Result<()> {
        let dev = Device::Cpu;
        let n = self.len;
        let flags = |v: &[bool]| {
            v.iter()
                .map(|b| f32::from(u8::from(*b)))
                .collect::<Vec<_>>()
        };
        let idx: Vec<f32> = self.action_idx.iter().map(|a| *a as f32).collect();
        tensors.push((
            format!("{REPLAY}obs"),
            Tensor::from_slice(&self.obs, (n, obs_dim), &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}next_obs"),
            Tensor::from_slice(&self.next_obs, (n, obs_dim), &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}action"),
            Tensor::from_slice(&self.action, (n, act_dim), &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}action_idx"),
            Tensor::from_vec(idx, n, &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}reward"),
            Tensor::from_slice(&self.reward, n, &dev)?,
        ));
        tensors.push((
            format!("{REPLAY}terminated"),
            Tensor::from_vec(flags(&self.terminated), n, &dev)?,
        ));
        Ok(())
    }

    /// The buffer [`Buffer::save`] wrote, with capacity `cap` and ring position `head`.
    pub(super) fn load(
        tensors: &HashMap<String, Tensor>,
        cap: usize,
        head: usize,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self> {
        let get = |name: &str| -> Result<Vec<f32>> {
            let key = format!("{REPLAY}{name}");
            let t = tensors
                .get(&key)
                .ok_or_else(|| Error::Snapshot(format!("missing tensor {key}")))?;
            Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
        };
        let reward = get("reward")?;
        let n = reward.len();
        let (obs, next_obs, action) = (get("obs")?, get("next_obs")?, get("action")?);
        let (action_idx, terminated) = (get("action_idx")?, get("terminated")?);
        if n > cap
            || head >= cap.max(1)
            || obs.len() != n * obs_dim
            || next_obs.len() != n * obs_dim
            || action.len() != n * act_dim
            || action_idx.len() != n
            || terminated.len() != n
        {
            return Err(Error::Snapshot(format!(
                "the replay does not fit this attacker ({n} rows, capacity {cap})"
            )));
        }
        Ok(Buffer {
            cap,
            len: n,
            head,
            obs,
            next_obs,
            action_idx: action_idx.iter().map(|a| *a as u32).collect(),
            action,
            reward,
            terminated: terminated.iter().map(|t| *t != 0.0).collect(),
        })
    }
}
