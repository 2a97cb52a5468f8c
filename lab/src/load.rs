//! Reading a user's files, the settings (TOML) and the weights (safetensors) a flag names;
//! every error names the flag.

use std::path::PathBuf;

use anyhow::Context;
use skysep_sim::policy::PolicySpec;

/// Reads an optional TOML file given by `flag` (defaults when absent); errors name the flag.
pub fn load_toml<T: serde::de::DeserializeOwned + Default>(
    path: &Option<PathBuf>,
    flag: &str,
) -> anyhow::Result<T> {
    let Some(p) = path else {
        return Ok(T::default());
    };
    let text = std::fs::read_to_string(p)
        .with_context(|| format!("{flag}: cannot read {}", p.display()))?;
    toml::from_str(&text).map_err(|e| anyhow::anyhow!("{flag} {}: {e}", p.display()))
}

/// Loads the ppoa2c weights `spec` points at (None for other kinds or no path).
pub fn load_weights(
    spec: &PolicySpec,
    flag: &str,
) -> anyhow::Result<Option<std::sync::Arc<skysep_sim::policy::Ppoa2cWeights>>> {
    let Some(path) = &spec.checkpoint else {
        return Ok(None);
    };
    let bytes =
        std::fs::read(path).with_context(|| format!("{flag}: cannot read {}", path.display()))?;
    let w = skysep_sim::policy::Ppoa2cWeights::from_safetensors(&bytes)
        .with_context(|| format!("{flag}: {}", path.display()))?;
    Ok(Some(std::sync::Arc::new(w)))
}
