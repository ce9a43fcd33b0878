use super::central::password_from_file;
use super::*;

#[test]
fn urls_keep_their_password_out_of_messages() {
    let c = Central::parse("postgres://st1:s3cret@127.0.0.1:5544/cubeqc", None).unwrap();
    assert_eq!(c.shown, "postgres://st1@127.0.0.1:5544/cubeqc");
    assert_eq!(format!("{c:?}"), c.shown);
    assert_eq!(redact("postgresql://a:b@h/db"), "postgres://a@h:5432/db");
    let e = Central::parse("postgres://s3cret@", None).unwrap_err().to_string();
    assert!(!e.contains("s3cret"), "{e}");
}

#[test]
fn the_pass_file_supplies_a_missing_password() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("pass");
    std::fs::write(&f, "# fleet\n127.0.0.1:5544:cubeqc:st1:one\n*:*:*:st2:two\n").unwrap();
    assert_eq!(password_from_file(&f, "127.0.0.1", 5544, "cubeqc", "st1").unwrap().as_deref(), Some("one"));
    assert_eq!(password_from_file(&f, "10.1.1.1", 1, "x", "st2").unwrap().as_deref(), Some("two"));
    assert_eq!(password_from_file(&f, "127.0.0.1", 5544, "cubeqc", "st3").unwrap(), None);
    std::fs::write(&f, "broken line\n").unwrap();
    assert!(password_from_file(&f, "h", 1, "d", "u").is_err());
}

#[test]
fn station_names_are_plain_identifiers() {
    for ok in ["st1", "kek-3", "Tokai_b"] {
        check_station_name(ok).unwrap();
    }
    for bad in ["", "1st", "a b", "x;drop", "é"] {
        assert!(check_station_name(bad).is_err(), "{bad}");
    }
}

#[test]
fn percent_encoded_parts_are_decoded_and_a_connection_string_is_never_echoed() {
    let c = Central::parse("postgres://st%31:p%40ss%3Aw%2Frd@127.0.0.1:5544/cube%71c", None).unwrap();
    assert_eq!(c.shown, "postgres://st1@127.0.0.1:5544/cubeqc");
    assert_eq!(c.user, "st1");
    let e = Central::parse("host=127.0.0.1 user=st1 password=secret-x dbname=cubeqc", None).unwrap_err().to_string();
    assert!(!e.contains("secret-x") && e.contains("not a postgres://ROLE"), "{e}");
    assert_eq!(redact("host=h password=secret-x"), "(not a postgres:// URL; not shown)");
    assert!(Central::parse("postgres://st1:bad%zz@h/db", None).is_err(), "a malformed escape");
}

#[test]
fn a_scram_verifier_is_what_reaches_the_server() {
    let v = super::central::scram_verifier("pw-one");
    // SCRAM-SHA-256$<iterations>:<salt>$<StoredKey>:<ServerKey> (RFC 5803), the password nowhere in it.
    assert!(v.starts_with("SCRAM-SHA-256$4096:"), "{v}");
    assert_eq!(v.matches('$').count(), 2);
    assert!(!v.contains("pw-one"));
    assert_ne!(v, super::central::scram_verifier("pw-one"), "a fresh salt each time");
}
