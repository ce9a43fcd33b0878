//! Input files read from disk: only regular files, checked by their kind before they are opened
//! (a FIFO opened for reading would block until a writer comes; a device could be endless), and
//! within a byte limit before they are read.

use std::path::Path;
use thiserror::Error;

/// What a path that is not a readable regular file is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NotRegular {
    Missing,
    DanglingLink,
    Directory,
    Fifo,
    Socket,
    BlockDevice,
    CharDevice,
    Other,
}

impl NotRegular {
    pub fn as_str(self) -> &'static str {
        match self {
            NotRegular::Missing => "does not exist",
            NotRegular::DanglingLink => "is a link to nothing (its target does not exist)",
            NotRegular::Directory => "is a folder, not a file",
            NotRegular::Fifo => "is a named pipe (FIFO), not a file",
            NotRegular::Socket => "is a socket, not a file",
            NotRegular::BlockDevice => "is a block device, not a file",
            NotRegular::CharDevice => "is a character device, not a file",
            NotRegular::Other => "is not a regular file",
        }
    }
}

#[derive(Debug, Error)]
pub enum FileError {
    #[error("{path} {}", kind.as_str())]
    NotRegular { path: String, kind: NotRegular },
    #[error("{path}: {bytes} bytes, more than the limit of {limit} bytes ({key})")]
    TooLarge { path: String, bytes: u64, limit: u64, key: &'static str },
    #[error("{path} is empty (0 bytes)")]
    Empty { path: String },
    #[error("cannot read {path}: {source}")]
    Io { path: String, source: std::io::Error },
}

/// The kind of a path that is not a regular file (links followed), or its metadata when it is one.
pub fn regular_file(path: &Path) -> Result<std::fs::Metadata, FileError> {
    use std::os::unix::fs::FileTypeExt;
    let name = || path.display().to_string();
    let not = |kind| FileError::NotRegular { path: name(), kind };
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(not(if std::fs::symlink_metadata(path).is_ok() {
                NotRegular::DanglingLink
            } else {
                NotRegular::Missing
            }));
        }
        Err(source) => return Err(FileError::Io { path: name(), source }),
    };
    let t = meta.file_type();
    let kind = if t.is_file() {
        return Ok(meta);
    } else if t.is_dir() {
        NotRegular::Directory
    } else if t.is_fifo() {
        NotRegular::Fifo
    } else if t.is_socket() {
        NotRegular::Socket
    } else if t.is_block_device() {
        NotRegular::BlockDevice
    } else if t.is_char_device() {
        NotRegular::CharDevice
    } else {
        NotRegular::Other
    };
    Err(not(kind))
}

/// Reads a regular file of at most `limit` bytes (`key` names the setting in the message) into
/// `buf` (cleared first). An empty file is refused: no decoder or parser has anything to say of it.
pub fn read_limited(path: &Path, limit: u64, key: &'static str, buf: &mut Vec<u8>) -> Result<(), FileError> {
    read_regular(path, limit, key, buf)?;
    if buf.is_empty() {
        return Err(FileError::Empty { path: path.display().to_string() });
    }
    Ok(())
}

/// A regular file of at most `limit` bytes into `buf` (cleared first); an empty one is read as empty.
fn read_regular(path: &Path, limit: u64, key: &'static str, buf: &mut Vec<u8>) -> Result<(), FileError> {
    use std::io::Read;
    let name = || path.display().to_string();
    let meta = regular_file(path)?;
    if meta.len() > limit {
        return Err(FileError::TooLarge { path: name(), bytes: meta.len(), limit, key });
    }
    buf.clear();
    let f = std::fs::File::open(path).map_err(|source| FileError::Io { path: name(), source })?;
    // The file may grow between the check and the read: never read past the limit.
    f.take(limit + 1).read_to_end(buf).map_err(|source| FileError::Io { path: name(), source })?;
    if buf.len() as u64 > limit {
        return Err(FileError::TooLarge { path: name(), bytes: buf.len() as u64, limit, key });
    }
    Ok(())
}

/// Text files the product reads (configuration, criteria, calibration, manifests, reference
/// values): far larger than any real one, far below the machine's memory.
pub const TEXT_FILE_LIMIT_BYTES: u64 = 256 << 20;

/// Reads a regular text file of at most [`TEXT_FILE_LIMIT_BYTES`] (an empty one is empty text).
pub fn read_text(path: &Path) -> Result<String, FileError> {
    let mut buf = Vec::new();
    read_regular(path, TEXT_FILE_LIMIT_BYTES, "text files", &mut buf)?;
    String::from_utf8(buf).map_err(|e| FileError::Io {
        path: path.display().to_string(),
        source: std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("not UTF-8 text (byte {})", e.utf8_error().valid_up_to()),
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_kind_of_path_is_refused_by_its_kind_without_opening_it() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path();
        std::fs::create_dir(p.join("face1.png")).unwrap();
        std::os::unix::fs::symlink(p.join("nowhere.png"), p.join("face2.png")).unwrap();
        let fifo = p.join("face3.png");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        let _sock = std::os::unix::net::UnixListener::bind(p.join("face4.png")).unwrap();
        std::fs::write(p.join("face5.png"), b"").unwrap();
        let kind = |name: &str| match regular_file(&p.join(name)) {
            Err(FileError::NotRegular { kind, .. }) => Some(kind),
            _ => None,
        };
        assert_eq!(kind("face1.png"), Some(NotRegular::Directory));
        assert_eq!(kind("face2.png"), Some(NotRegular::DanglingLink));
        assert_eq!(kind("face3.png"), Some(NotRegular::Fifo));
        assert_eq!(kind("face4.png"), Some(NotRegular::Socket));
        assert_eq!(kind("face6.png"), Some(NotRegular::Missing));
        assert_eq!(
            regular_file(Path::new("/dev/null")).err().map(|e| e.to_string()),
            Some("/dev/null is a character device, not a file".into())
        );
        // Reading the FIFO would block this test forever: it is refused before it is opened.
        let mut buf = Vec::new();
        let e = read_limited(&fifo, 1 << 20, "limits.max_file_bytes", &mut buf).unwrap_err().to_string();
        assert!(e.ends_with("face3.png is a named pipe (FIFO), not a file"), "{e}");
        let e = read_limited(&p.join("face5.png"), 1 << 20, "limits.max_file_bytes", &mut buf).unwrap_err();
        assert!(e.to_string().ends_with("face5.png is empty (0 bytes)"), "{e}");
        std::fs::write(p.join("big.png"), vec![1u8; 5000]).unwrap();
        let e = read_limited(&p.join("big.png"), 4096, "limits.max_file_bytes", &mut buf).unwrap_err().to_string();
        assert!(e.ends_with("big.png: 5000 bytes, more than the limit of 4096 bytes (limits.max_file_bytes)"), "{e}");
    }
}
