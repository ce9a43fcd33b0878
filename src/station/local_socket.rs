//! The service's Unix sockets, for other processes on the station PC (`cubeqc estop`, `status`,
//! `reset`, `recover`, `start`, `trigger`).
//!
//! - They live in a folder of their own beside the database (`station.sqlite.sockets/`), made by
//!   the service, owned by its user and not writable by its group (mode 0750), so that nobody else
//!   can put a socket of their own in its place; the sockets are 0660 (the group connects).
//! - Every connection is served at once on a thread of its own, and its request line must arrive
//!   within [`REQUEST_DEADLINE`]: a client that connects and says nothing delays no one.
//! - Each side knows who the other is from the kernel (`SO_PEERCRED`): the service records the
//!   Unix user of every request, and a client believes an answer only from a process of the user
//!   that owns the database's folder (the service's user) or root.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::io::AsRawFd;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How long a connection may take to send its request line.
pub const REQUEST_DEADLINE: Duration = Duration::from_millis(200);

/// Connections served at the same time; more are closed at once (each lasts at most the deadline
/// unless it asked for something).
const MAX_CONNECTIONS: usize = 256;

/// `db` with `suffix` appended (`station.sqlite` → `station.sqlite.sockets`).
pub fn beside(db: &Path, suffix: &str) -> PathBuf {
    let mut p = db.as_os_str().to_owned();
    p.push(suffix);
    PathBuf::from(p)
}

/// The folder of the service's sockets for `db`.
pub fn socket_dir(db: &Path) -> PathBuf {
    beside(db, ".sockets")
}

/// The process at the other end of a connection, as the kernel says.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Peer {
    pub pid: i32,
    pub uid: u32,
    pub gid: u32,
}

impl Peer {
    /// The Unix login of the peer's user (its uid when it has none).
    pub fn login(&self) -> String {
        user_name(self.uid).unwrap_or_else(|| format!("uid {}", self.uid))
    }
}

/// The credentials of the process at the other end of `stream` (`SO_PEERCRED`).
pub fn peer(stream: &UnixStream) -> std::io::Result<Peer> {
    let mut cred = libc::ucred { pid: 0, uid: 0, gid: 0 };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: `cred` and `len` are valid for writes of the sizes given, and the descriptor is
    // open for the lifetime of `stream`.
    let r = unsafe {
        libc::getsockopt(
            stream.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&mut cred as *mut libc::ucred).cast(),
            &mut len,
        )
    };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(Peer { pid: cred.pid, uid: cred.uid, gid: cred.gid })
}

/// The login name of `uid`, from the password database.
pub fn user_name(uid: u32) -> Option<String> {
    let mut buf = vec![0u8; 4096];
    let mut pwd: libc::passwd = unsafe { std::mem::zeroed() };
    let mut out: *mut libc::passwd = std::ptr::null_mut();
    // SAFETY: every pointer is valid for the sizes given; `out` is null or points at `pwd`.
    let r = unsafe { libc::getpwuid_r(uid, &mut pwd, buf.as_mut_ptr().cast(), buf.len(), &mut out) };
    if r != 0 || out.is_null() || pwd.pw_name.is_null() {
        return None;
    }
    // SAFETY: getpwuid_r succeeded, so pw_name points at a NUL-terminated string inside `buf`.
    let name = unsafe { std::ffi::CStr::from_ptr(pwd.pw_name) };
    Some(name.to_string_lossy().into_owned())
}

/// The uid of the calling process.
pub fn own_uid() -> u32 {
    // SAFETY: getuid cannot fail.
    unsafe { libc::getuid() }
}

/// The user the service runs as for `db`: the owner of the database's folder (a group member
/// can replace files in a group-writable folder, never the folder's owner).
pub fn service_uid(db: &Path) -> std::io::Result<u32> {
    let dir = match db.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    Ok(std::fs::metadata(dir)?.uid())
}

/// Why a client does not believe the process it reached.
pub fn check_server(db: &Path, stream: &UnixStream, path: &Path) -> Result<(), String> {
    let want = service_uid(db).map_err(|e| format!("{}: {e}", db.display()))?;
    let got = peer(stream).map_err(|e| format!("{}: cannot ask who answers: {e}", path.display()))?;
    if got.uid == want || got.uid == 0 {
        return Ok(());
    }
    Err(format!(
        "{}: answered by a process of {} (uid {}), not the service's user {} (uid {want}): not believed",
        path.display(),
        got.login(),
        got.uid,
        user_name(want).unwrap_or_default(),
    ))
}

/// The listening side; removes its socket when dropped.
pub struct LocalSocket {
    path: PathBuf,
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Makes the socket folder: owned by this process's user, 0750; refuses one that others could write
/// or that another user owns.
fn make_dir(dir: &Path) -> std::io::Result<()> {
    match std::fs::symlink_metadata(dir) {
        Ok(m) if m.is_dir() && m.uid() == own_uid() => {}
        Ok(_) => {
            return Err(std::io::Error::new(
                std::io::ErrorKind::PermissionDenied,
                format!("{} is not a folder of this user: remove it", dir.display()),
            ))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => std::fs::create_dir(dir)?,
        Err(e) => return Err(e),
    }
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o750))
}

impl LocalSocket {
    /// Listens on `path` (in its own folder, see the module) on a thread named `thread`; each
    /// connection goes to `handle` on a thread of its own, with its peer and the request line
    /// (read within [`REQUEST_DEADLINE`]; a connection that sends none is closed).
    pub fn start(
        path: PathBuf,
        thread: &str,
        handle: impl Fn(UnixStream, Peer, String) + Send + Sync + 'static,
    ) -> std::io::Result<Self> {
        if let Some(dir) = path.parent() {
            make_dir(dir)?;
        }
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
        let handle = Arc::new(handle);
        let open = Arc::new(AtomicUsize::new(0));
        let thread = std::thread::Builder::new().name(name.clone()).spawn(move || {
            while !q.load(Ordering::SeqCst) {
                match listener.accept() {
                    Ok((stream, _)) => {
                        if open.load(Ordering::SeqCst) >= MAX_CONNECTIONS {
                            tracing::warn!("{name}: {MAX_CONNECTIONS} connections open: one more closed");
                            continue;
                        }
                        open.fetch_add(1, Ordering::SeqCst);
                        let (h, o) = (handle.clone(), open.clone());
                        let served = std::thread::Builder::new().name(format!("{name}-conn")).spawn(move || {
                            serve(stream, h.as_ref());
                            o.fetch_sub(1, Ordering::SeqCst);
                        });
                        if let Err(e) = served {
                            tracing::warn!("{name}: cannot serve a connection: {e}");
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(2))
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

/// Reads the request line within the deadline and hands it on.
fn serve(stream: UnixStream, handle: &(impl Fn(UnixStream, Peer, String) + ?Sized)) {
    use std::io::Read;
    if stream.set_nonblocking(false).is_err() {
        return;
    }
    let Ok(peer) = peer(&stream) else { return };
    let deadline = std::time::Instant::now() + REQUEST_DEADLINE;
    let mut line = Vec::new();
    let mut byte = [0u8; 1];
    let mut reader = &stream;
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() || stream.set_read_timeout(Some(left)).is_err() {
            return;
        }
        match reader.read(&mut byte) {
            Ok(1) if byte[0] == b'\n' => break,
            Ok(1) if line.len() < 1024 => line.push(byte[0]),
            _ => return,
        }
    }
    let _ = stream.set_read_timeout(None);
    handle(stream, peer, String::from_utf8_lossy(&line).trim().to_string());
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
