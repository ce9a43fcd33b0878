//! Reading the product's TOML files (`config/`, `calibration/`) with errors that name the file, the
//! line and the key.

use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: {key} = {value}: {why}")]
    Invalid { path: String, key: &'static str, value: String, why: &'static str },
}

/// Reads a TOML file into `T`, with the file, line and key in the message on failure.
pub fn load_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
    parse_toml(&text, &path.display().to_string())
}

/// Loads `path` with `load` when the file exists; a missing file means the built-in defaults.
pub fn load_or_default<T: Default>(
    path: &Path,
    load: impl Fn(&Path) -> Result<T, ConfigError>,
) -> Result<T, ConfigError> {
    if path.is_file() {
        load(path)
    } else {
        Ok(T::default())
    }
}

/// Parses TOML text; `origin` names the text in error messages.
pub fn parse_toml<T: serde::de::DeserializeOwned>(text: &str, origin: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| {
        let line = e.span().map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
        let message = match line {
            Some(l) => format!("line {l}: {}", e.message()),
            None => e.message().to_string(),
        };
        ConfigError::Parse { path: origin.to_string(), message }
    })
}
