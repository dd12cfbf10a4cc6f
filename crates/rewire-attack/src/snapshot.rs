//! Snapshot bytes: a safetensors buffer whose tensors are the networks' parameters and whose
//! `__metadata__` holds the method name and the JSON of the non-tensor state.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use serde::{de::DeserializeOwned, Serialize};

use crate::{Error, Result};

const METHOD_KEY: &str = "rewire.attack.method";
const STATE_KEY: &str = "rewire.attack.state";

fn snap_err(e: impl std::fmt::Display) -> Error {
    Error::Snapshot(e.to_string())
}

/// Serialises `tensors` and `state`.
pub(crate) fn write<S: Serialize>(
    method: &str,
    tensors: Vec<(String, Tensor)>,
    state: &S,
) -> Result<Vec<u8>> {
    let mut meta = HashMap::new();
    meta.insert(METHOD_KEY.to_string(), method.to_string());
    meta.insert(
        STATE_KEY.to_string(),
        serde_json::to_string(state).map_err(snap_err)?,
    );
    let mut tensors = tensors;
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    safetensors::serialize(tensors, Some(meta)).map_err(snap_err)
}

/// Parses bytes written by [`write`] for `method`: the tensors and the state.
pub(crate) fn read<S: DeserializeOwned>(
    method: &str,
    bytes: &[u8],
) -> Result<(HashMap<String, Tensor>, S)> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(snap_err)?;
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes).map_err(snap_err)?;
    let meta = header
        .metadata()
        .clone()
        .ok_or_else(|| snap_err("no rewire metadata (not an attacker snapshot)"))?;
    let got = meta
        .get(METHOD_KEY)
        .ok_or_else(|| snap_err("no rewire metadata (not an attacker snapshot)"))?;
    if got != method {
        return Err(snap_err(format!(
            "snapshot of a {got} attacker, this one is {method}"
        )));
    }
    let state = serde_json::from_str(
        meta.get(STATE_KEY)
            .ok_or_else(|| snap_err("no attacker state in the metadata"))?,
    )
    .map_err(snap_err)?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        let t = candle_core::safetensors::Load::load(&view, &Device::Cpu)?;
        tensors.insert(name, t);
    }
    Ok((tensors, state))
}
