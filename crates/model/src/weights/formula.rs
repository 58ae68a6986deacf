//! The formula weights of the parity fixtures (`shared/fixtures/README.md`): every tensor of a
//! `*_weights_manifest.json` is `w[i] = offset + scale · sin(phase + step · i)`, computed in
//! f64 and cast to f32, so any implementation can rebuild the official model exactly.

use std::collections::BTreeMap;

use super::HostTensor;

/// Rebuilds the tensors a manifest describes, under their official names; rows of kind
/// `buffer` (the sinusoidal table, which the module computes) are skipped.
pub fn formula_weights(manifest_json: &str) -> Result<BTreeMap<String, HostTensor>, String> {
    let json: serde_json::Value =
        serde_json::from_str(manifest_json).map_err(|e| format!("manifest is not JSON: {e}"))?;
    let step = json["step"]
        .as_f64()
        .ok_or("manifest has no numeric `step`")?;
    let rows = json["tensors"]
        .as_array()
        .ok_or("manifest has no `tensors` list")?;
    let mut out = BTreeMap::new();
    for (i, t) in rows.iter().enumerate() {
        if t.get("kind").and_then(|k| k.as_str()) == Some("buffer") {
            continue;
        }
        let key = t["key"]
            .as_str()
            .ok_or_else(|| format!("tensor row {i} has no `key`"))?;
        let shape: Vec<usize> = t["shape"]
            .as_array()
            .ok_or_else(|| format!("`{key}` has no `shape`"))?
            .iter()
            .map(|d| {
                d.as_u64()
                    .map(|d| d as usize)
                    .ok_or_else(|| format!("`{key}` has a bad dimension {d}"))
            })
            .collect::<Result<_, _>>()?;
        let num = |name: &str| {
            t[name]
                .as_f64()
                .ok_or_else(|| format!("`{key}` has no numeric `{name}`"))
        };
        let (offset, scale, phase) = (num("offset")?, num("scale")?, num("phase")?);
        let n: usize = shape.iter().product();
        let data = (0..n)
            .map(|i| (offset + scale * (phase + step * i as f64).sin()) as f32)
            .collect();
        out.insert(key.to_owned(), HostTensor::new(shape, data));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn follows_the_rule() {
        let m = r#"{"step": 0.731, "tensors": [
            {"key": "a", "shape": [2, 2], "offset": 1.0, "scale": 0.5, "phase": 0.25},
            {"key": "pe", "shape": [1, 2], "kind": "buffer"}]}"#;
        let w = formula_weights(m).expect("parses");
        assert_eq!(w.len(), 1);
        let expect: Vec<f32> = (0..4)
            .map(|i| (1.0 + 0.5 * (0.25 + 0.731 * i as f64).sin()) as f32)
            .collect();
        assert_eq!(w["a"].data, expect);
        assert!(formula_weights(r#"{"step": 1}"#).is_err());
    }
}
