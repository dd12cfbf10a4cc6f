//! Snapshot bytes: a safetensors buffer whose tensors are the networks' parameters (and, with
//! Adam, its moments) and whose `__metadata__` holds the format version, the method name and
//! the JSON of the non-tensor state.
//!
//! Format versions: 1 (no `rewire.attack.format` key) had no optimiser state; 2 adds Adam's
//! moments (tensors `adam.m.NAME`, `adam.v.NAME`) and step counts to bi-level snapshots. A
//! reader takes every version up to its own and refuses newer ones, rather than silently
//! dropping state it does not know.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use serde::{de::DeserializeOwned, Serialize};

use crate::{Error, Result};

const METHOD_KEY: &str = "rewire.attack.method";
const STATE_KEY: &str = "rewire.attack.state";
const FORMAT_KEY: &str = "rewire.attack.format";
/// The format this build writes (and the newest it reads).
pub(crate) const FORMAT: u32 = 2;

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
    meta.insert(FORMAT_KEY.to_string(), FORMAT.to_string());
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
    let format = match meta.get(FORMAT_KEY) {
        None => 1,
        Some(v) => v
            .parse::<u32>()
            .map_err(|_| snap_err(format!("snapshot format {v:?} is not a number")))?,
    };
    if format == 0 || format > FORMAT {
        return Err(snap_err(format!(
            "snapshot format {format}; this build reads formats 1 to {FORMAT}"
        )));
    }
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

/// Copies of every parameter in `vars`, named as the map names them.
pub(crate) fn var_tensors(vars: &candle_nn::VarMap) -> Result<Vec<(String, Tensor)>> {
    let data = vars.data().lock().expect("VarMap lock poisoned");
    data.iter()
        .map(|(name, var)| Ok((name.clone(), var.as_tensor().copy()?)))
        .collect()
}

/// Sets every parameter in `vars` from `tensors` (what [`var_tensors`] wrote; other names
/// are ignored). All are checked before any is set, so that a bad snapshot changes nothing.
pub(crate) fn set_vars(vars: &candle_nn::VarMap, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let data = vars.data().lock().expect("VarMap lock poisoned");
    let mut found = Vec::with_capacity(data.len());
    for (name, var) in data.iter() {
        let t = tensors
            .get(name)
            .filter(|t| t.dims() == var.dims())
            .ok_or_else(|| {
                snap_err(format!(
                    "tensor {name} missing or of another shape (built from a different config?)"
                ))
            })?;
        found.push((var, t));
    }
    for (var, t) in found {
        var.set(t)?;
    }
    Ok(())
}

/// Checks that `bytes` are a snapshot of a `method` attacker in a format this build reads,
/// without restoring it (for a restore that has to wait until the attacker exists).
pub fn check(method: crate::Method, bytes: &[u8]) -> Result<()> {
    read::<serde_json::Value>(method.name(), bytes).map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_meta(meta: &[(&str, &str)]) -> Vec<u8> {
        let meta = meta
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect::<HashMap<_, _>>();
        let t = Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap();
        safetensors::serialize(vec![("w".to_string(), t)], Some(meta)).unwrap()
    }

    #[test]
    fn formats_up_to_this_one_are_read_and_newer_ones_refused() {
        let bytes = write("random", vec![], &7u32).unwrap();
        let (_, state): (_, u32) = read("random", &bytes).unwrap();
        assert_eq!(state, 7);
        // Format 1 had no format key.
        let v1 = with_meta(&[(METHOD_KEY, "random"), (STATE_KEY, "7")]);
        let (tensors, state): (_, u32) = read("random", &v1).unwrap();
        assert_eq!((tensors.len(), state), (1, 7));
        for (format, why) in [
            ("3", "formats 1 to 2"),
            ("0", "formats 1 to 2"),
            ("x", "not a number"),
        ] {
            let bytes = with_meta(&[
                (FORMAT_KEY, format),
                (METHOD_KEY, "random"),
                (STATE_KEY, "7"),
            ]);
            let err = read::<u32>("random", &bytes).unwrap_err().to_string();
            assert!(err.contains(why), "format {format}: {err}");
        }
        assert!(check(crate::Method::Random, &bytes).is_ok());
        let err = check(crate::Method::Bilevel, &bytes)
            .unwrap_err()
            .to_string();
        assert!(err.contains("random attacker"), "{err}");
        assert!(check(crate::Method::Random, b"garbage").is_err());
    }
}
