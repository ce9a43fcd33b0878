//! Users, roles and the audit trail through the real binary: passwords only as Argon2id hashes, the
//! hash chain verified, and rows altered or removed behind the software's back found.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

fn cubeqc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cubeqc"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// Runs the binary with `stdin` fed in; (exit code, stdout, stderr).
fn run(args: &[&str], db: &Path, stdin: &str) -> (Option<i32>, String, String) {
    let mut child = cubeqc()
        .args(args)
        .arg("--db")
        .arg(db)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(stdin.as_bytes()).unwrap();
    let o = child.wait_with_output().unwrap();
    (o.status.code(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn file_contains(path: &Path, needle: &[u8]) -> bool {
    std::fs::read(path).map(|b| b.windows(needle.len()).any(|w| w == needle)).unwrap_or(false)
}

#[test]
fn users_are_added_with_hashed_passwords_and_every_change_is_in_the_trail() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("station.sqlite");
    let (code, out, err) =
        run(&["user", "add", "lead1", "--role", "lead", "--password-stdin"], &db, "tulip-Anvil-42\n");
    assert_eq!(code, Some(0), "{out}{err}");
    assert_eq!(out.trim(), "user lead1 added as lead");
    // Nowhere in the database, its journal or the output: the password in clear.
    for f in ["station.sqlite", "station.sqlite-wal", "station.sqlite-journal"] {
        assert!(!file_contains(&dir.path().join(f), b"tulip-Anvil-42"), "{f} holds the password");
    }
    assert!(!out.contains("tulip") && !err.contains("tulip"));
    let conn = rusqlite::Connection::open(&db).unwrap();
    let phc: String = conn.query_row("SELECT password_phc FROM users WHERE name = 'lead1'", [], |r| r.get(0)).unwrap();
    assert!(phc.starts_with("$argon2id$v=19$"), "{phc}");

    // The password never on the command line; no second user of the same name; a short password refused.
    let (code, _, err) = run(&["user", "add", "lead2", "--role", "lead"], &db, "");
    assert_eq!(code, Some(2));
    assert!(err.contains("--password-stdin"), "{err}");
    let (code, _, err) = run(&["user", "add", "lead1", "--role", "admin", "--password-stdin"], &db, "another-one-9\n");
    assert_eq!(code, Some(2));
    assert!(err.contains("user lead1 exists"), "{err}");
    let (code, _, err) = run(&["user", "add", "op", "--role", "operator", "--password-stdin"], &db, "short\n");
    assert_eq!(code, Some(2));
    assert!(err.contains("at least 8 characters"), "{err}");
    let (code, _, err) = run(&["user", "add", "x", "--role", "chief", "--password-stdin"], &db, "");
    assert_eq!(code, Some(2));
    assert!(err.contains("operator, lead, admin"), "{err}");

    let (code, out, _) = run(&["user", "role", "lead1", "--role", "admin"], &db, "");
    assert_eq!(code, Some(0), "{out}");
    let (code, out, _) = run(&["user", "disable", "lead1"], &db, "");
    assert_eq!(code, Some(0), "{out}");
    let (_, out, _) = run(&["user", "list"], &db, "");
    assert!(out.starts_with("lead1  admin  disabled  created "), "{out}");
    // A disabled user cannot sign in, with the right password.
    let mut d = cubeqc::station::db::Database::open(&db).unwrap();
    let r = d.sign_in("lead1", "tulip-Anvil-42").unwrap();
    assert_eq!(r, Err(cubeqc::station::access::AccessError::Disabled("lead1".into())));
    drop(d);

    let (code, out, _) = run(&["audit", "verify"], &db, "");
    assert_eq!(code, Some(0), "{out}");
    assert!(out.starts_with("audit trail intact: 4 rows, head "), "{out}");
    let (code, csv, _) = run(&["audit", "export"], &db, "");
    assert_eq!(code, Some(0));
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 5, "{csv}");
    assert!(lines[0].starts_with("id,utc,user,role,action,object,before,after,prev_hash,hash"), "{}", lines[0]);
    for (line, action) in lines[1..].iter().zip(["user added", "role changed", "user disabled", "sign in refused"]) {
        assert!(line.contains(&format!(",{action},")), "{line}");
    }
}

#[test]
fn a_trail_altered_behind_the_softwares_back_is_found() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("station.sqlite");
    for (name, pw) in [("lead1", "first-pass-1\n"), ("lead2", "second-pass-2\n"), ("lead3", "third-pass-3\n")] {
        let (code, out, err) = run(&["user", "add", name, "--role", "lead", "--password-stdin"], &db, pw);
        assert_eq!(code, Some(0), "{out}{err}");
    }
    let copy = dir.path().join("copy.sqlite");
    std::fs::copy(&db, &copy).unwrap();
    let conn = rusqlite::Connection::open(&db).unwrap();
    // The software's own guard: rows cannot be updated or deleted through SQL.
    let e = conn.execute("UPDATE audit SET after = 'admin' WHERE id = 1", []).unwrap_err().to_string();
    assert!(e.contains("append-only"), "{e}");
    assert!(conn.execute("DELETE FROM audit WHERE id = 2", []).is_err());
    // Someone with the file drops the guard and promotes lead1 after the fact.
    conn.execute_batch("DROP TRIGGER audit_no_update; UPDATE audit SET after = 'admin' WHERE id = 1;").unwrap();
    drop(conn);
    let (code, out, _) = run(&["audit", "verify"], &db, "");
    assert_eq!(code, Some(1), "{out}");
    assert!(out.starts_with("audit trail broken at row 1: its content does not match its hash"), "{out}");
    // … or removes the row that shows lead2 was added.
    let conn = rusqlite::Connection::open(&copy).unwrap();
    conn.execute_batch("DROP TRIGGER audit_no_delete; DELETE FROM audit WHERE id = 2;").unwrap();
    drop(conn);
    let (code, out, _) = run(&["audit", "verify"], &copy, "");
    assert_eq!(code, Some(1), "{out}");
    assert!(out.starts_with("audit trail broken at row 2: row missing"), "{out}");
}
