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

/// Writes a file atomically: into a temporary file beside it, flushed to disk, then renamed over
/// the old one (and the folder synced), so that a crash or a full disk leaves either the old file or
/// the new one, never half of one. Creates the folder when needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let dir = match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(d) => {
            std::fs::create_dir_all(d)?;
            d.to_path_buf()
        }
        None => std::path::PathBuf::from("."),
    };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        // The rename itself is durable once the folder is synced.
        std::fs::File::open(&dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_atomic_write_replaces_the_file_or_leaves_it_as_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/cal.toml");
        write_atomic(&path, b"version = 1\n").unwrap();
        write_atomic(&path, b"version = 2\n").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "version = 2\n");
        // A folder where the temporary file goes: the write fails, the old file stays whole.
        std::fs::create_dir(dir.path().join(format!("sub/.cal.toml.tmp-{}", std::process::id()))).unwrap();
        assert!(write_atomic(&path, b"version = 3\n").is_err());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "version = 2\n");
        let names: Vec<_> =
            std::fs::read_dir(dir.path().join("sub")).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }
}
