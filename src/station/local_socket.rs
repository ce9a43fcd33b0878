//! A Unix socket beside a station's database, for another process of the station's group
//! (`cubeqc estop`, `cubeqc trigger`): mode 0660, one listening thread that hands each connection
//! to its handler, a socket left by a dead service replaced, the file removed when dropped.

use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// `db` with `suffix` appended (`station.sqlite` → `station.sqlite.estop.sock`).
pub fn beside(db: &Path, suffix: &str) -> PathBuf {
    let mut p = db.as_os_str().to_owned();
    p.push(suffix);
    PathBuf::from(p)
}

/// The listening side; removes its socket when dropped.
pub struct LocalSocket {
    path: PathBuf,
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LocalSocket {
    /// Listens on `path` on a thread named `thread`; each connection goes to `handle`, one at a time.
    pub fn start(path: PathBuf, thread: &str, handle: impl Fn(UnixStream) + Send + 'static) -> std::io::Result<Self> {
        // A socket left by a service that died: nobody answers on it.
        if path.exists() && UnixStream::connect(&path).is_err() {
            std::fs::remove_file(&path)?;
        }
        let listener = UnixListener::bind(&path)?;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o660))?;
        listener.set_nonblocking(true)?;
        let quit = Arc::new(AtomicBool::new(false));
        let q = quit.clone();
        let name = thread.to_string();
        let thread = std::thread::Builder::new().name(name.clone()).spawn(move || {
            while !q.load(Ordering::SeqCst) {
                match listener.accept() {
                    Ok((stream, _)) => {
                        let _ = stream.set_nonblocking(false);
                        handle(stream)
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(5))
                    }
                    Err(e) => tracing::warn!("{name}: {e}"),
                }
            }
        })?;
        Ok(Self { path, quit, thread: Some(thread) })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for LocalSocket {
    fn drop(&mut self) {
        self.quit.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.path);
    }
}
