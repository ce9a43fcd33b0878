//! Reading the product's TOML files (`config/`, `calibration/`) with errors that name the file, the
//! line and the key.

use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error(transparent)]
    File(#[from] crate::files::FileError),
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: {key} = {value}: {why}")]
    Invalid { path: String, key: &'static str, value: String, why: &'static str },
}

/// Writes a file atomically: into a temporary file beside it, flushed to disk, then renamed over
/// the old one (and the folder synced), so that a crash or a full disk leaves either the old file or
/// the new one, never half of one. Creates the folder when needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// [`write_atomic`] for a file written piece by piece: `write` gets a buffered writer on the
/// temporary file.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
) -> std::io::Result<()> {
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
        let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
        write(&mut f)?;
        f.flush()?;
        let f = f.into_inner().map_err(|e| e.into_error())?;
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
    // Only a regular file: a FIFO or a device in a configuration's place is refused by its kind.
    let text = crate::files::read_text(path)?;
    parse_toml(&text, &path.display().to_string())
}

/// Loads `path` with `load` when something is there; nothing at all means the built-in defaults.
/// Anything that is not a regular file (a folder, a FIFO, a dangling link) is refused by `load`
/// by its kind, never taken for "no file".
pub fn load_or_default<T: Default>(
    path: &Path,
    load: impl Fn(&Path) -> Result<T, ConfigError>,
) -> Result<T, ConfigError> {
    if std::fs::symlink_metadata(path).is_ok() {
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

/// One step into a TOML value: a table's key or an array's index.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Seg {
    Key(String),
    Index(usize),
}

/// A leaf of a settings tree (a number, string, boolean or date) and its dotted name, e.g.
/// `board.port` or `cameras.sources[2].fourcc`: how forms, diffs and the audit trail name keys.
#[derive(Clone, Debug, PartialEq)]
pub struct Leaf {
    pub name: String,
    pub path: Vec<Seg>,
}

/// Every leaf of `v`, tables in their key order, arrays by index.
pub fn leaves(v: &toml::Value) -> Vec<Leaf> {
    fn walk(v: &toml::Value, name: String, path: Vec<Seg>, out: &mut Vec<Leaf>) {
        match v {
            toml::Value::Table(t) => {
                for (k, x) in t {
                    let n = if name.is_empty() { k.clone() } else { format!("{name}.{k}") };
                    let mut p = path.clone();
                    p.push(Seg::Key(k.clone()));
                    walk(x, n, p, out);
                }
            }
            toml::Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    let mut p = path.clone();
                    p.push(Seg::Index(i));
                    walk(x, format!("{name}[{i}]"), p, out);
                }
            }
            _ => out.push(Leaf { name, path }),
        }
    }
    let mut out = Vec::new();
    walk(v, String::new(), Vec::new(), &mut out);
    out
}

/// The value at `path`.
pub fn value_at<'a>(v: &'a toml::Value, path: &[Seg]) -> Option<&'a toml::Value> {
    path.iter().try_fold(v, |v, s| match s {
        Seg::Key(k) => v.get(k.as_str()),
        Seg::Index(i) => v.get(*i),
    })
}

pub fn value_at_mut<'a>(v: &'a mut toml::Value, path: &[Seg]) -> Option<&'a mut toml::Value> {
    path.iter().try_fold(v, |v, s| match s {
        Seg::Key(k) => v.get_mut(k.as_str()),
        Seg::Index(i) => v.get_mut(*i),
    })
}

/// A settings value as a TOML tree (what forms edit).
pub fn to_value<T: serde::Serialize>(settings: &T) -> Result<toml::Value, ConfigError> {
    toml::Value::try_from(settings).map_err(|e| ConfigError::Parse { path: "settings".into(), message: e.to_string() })
}

/// A key whose value differs between two versions of the same settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Change {
    pub key: String,
    pub before: String,
    pub after: String,
}

impl Change {
    pub fn text(&self) -> String {
        format!("{}: {} → {}", self.key, self.before, self.after)
    }
}

/// The leaves whose values differ between trees `a` and `b`: those of `b` in its order, then
/// those of `a` that `b` no longer has (array elements that went away).
fn changed_leaves(a: &toml::Value, b: &toml::Value) -> Vec<Leaf> {
    let mut out: Vec<Leaf> = leaves(b).into_iter().filter(|l| value_at(a, &l.path) != value_at(b, &l.path)).collect();
    out.extend(leaves(a).into_iter().filter(|l| value_at(b, &l.path).is_none()));
    out
}

/// The leaves that differ between `old` and `new` (values written as in TOML).
pub fn changes<T: serde::Serialize>(old: &T, new: &T) -> Result<Vec<Change>, ConfigError> {
    let (a, b) = (to_value(old)?, to_value(new)?);
    let text = |v: Option<&toml::Value>| v.map(|v| v.to_string()).unwrap_or_else(|| "(none)".into());
    Ok(changed_leaves(&a, &b)
        .into_iter()
        .map(|l| Change { before: text(value_at(&a, &l.path)), after: text(value_at(&b, &l.path)), key: l.name })
        .collect())
}

/// The text of a settings file with the values that differ between `old` and `new` rewritten, and
/// everything else (comments, order, layout, keys left to their defaults) as it was. A changed
/// value inside an array rewrites the whole array, keeping its trailing comment. `origin` names the
/// file in error messages.
pub fn edit_document<T: serde::Serialize>(text: &str, old: &T, new: &T, origin: &str) -> Result<String, ConfigError> {
    let parse_error = |message: String| ConfigError::Parse { path: origin.to_string(), message };
    let mut doc: toml_edit::DocumentMut = text.parse().map_err(|e: toml_edit::TomlError| parse_error(e.to_string()))?;
    let (a, b) = (to_value(old)?, to_value(new)?);
    // The items to rewrite: each changed leaf's path up to its first array index.
    let mut items: Vec<Vec<String>> = Vec::new();
    for l in changed_leaves(&a, &b) {
        let keys: Vec<String> = l
            .path
            .iter()
            .map_while(|s| match s {
                Seg::Key(k) => Some(k.clone()),
                Seg::Index(_) => None,
            })
            .collect();
        if !items.contains(&keys) {
            items.push(keys);
        }
    }
    for keys in items {
        let path: Vec<Seg> = keys.iter().cloned().map(Seg::Key).collect();
        let Some(value) = value_at(&b, &path) else { continue };
        let Some((last, tables)) = keys.split_last() else { continue };
        let mut table = doc.as_table_mut();
        for k in tables {
            let entry = table.entry(k).or_insert_with(toml_edit::table);
            table = entry.as_table_mut().ok_or_else(|| parse_error(format!("{k} is not a table")))?;
        }
        let mut new_value: toml_edit::Value =
            value.to_string().parse().map_err(|e: toml_edit::TomlError| parse_error(e.to_string()))?;
        if let Some(toml_edit::Item::Value(old_value)) = table.get(last) {
            // The old value's trailing comment stays with the key.
            *new_value.decor_mut() = old_value.decor().clone();
            if let (Some(old_array), toml_edit::Value::Array(arr)) = (old_value.as_array(), &mut new_value) {
                // An array written one element per line stays so.
                if old_array
                    .iter()
                    .any(|x| x.decor().prefix().and_then(|p| p.as_str()).is_some_and(|p| p.contains('\n')))
                {
                    for x in arr.iter_mut() {
                        x.decor_mut().set_prefix("\n  ");
                    }
                    arr.set_trailing("\n");
                    arr.set_trailing_comma(true);
                }
            }
        }
        // Replaced in place: the key keeps its own comments (those on the lines above it).
        match table.get_mut(last) {
            Some(item) => *item = toml_edit::Item::Value(new_value),
            None => {
                table.insert(last, toml_edit::Item::Value(new_value));
            }
        }
    }
    Ok(doc.to_string())
}

/// A URL without the password of its user part (`scheme://user:secret@host/…` →
/// `scheme://user@host/…`); text that is not a `scheme://` URL may hold a secret anywhere (a
/// key=value connection string), so it is replaced as a whole.
pub fn redact_url(url: &str) -> String {
    if url.is_empty() {
        return String::new();
    }
    let Some((scheme, rest)) = url.split_once("://") else { return "(not a URL; not shown)".into() };
    let (authority, path) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    match authority.rsplit_once('@') {
        Some((userinfo, host)) => {
            let user = userinfo.split(':').next().unwrap_or("");
            format!("{scheme}://{user}@{host}{path}")
        }
        None => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_url_loses_its_password_and_other_text_is_not_shown() {
        assert_eq!(redact_url("postgres://st1:pw-one@10.0.0.5:5432/cubeqc"), "postgres://st1@10.0.0.5:5432/cubeqc");
        assert_eq!(redact_url("postgres://st1@host/cubeqc"), "postgres://st1@host/cubeqc");
        // A password with '@' in it (written raw): everything before the last '@' is user info.
        assert_eq!(redact_url("postgres://st1:p@ss@host/db"), "postgres://st1@host/db");
        assert_eq!(redact_url("host=h password=secret dbname=cubeqc"), "(not a URL; not shown)");
        assert_eq!(redact_url(""), "");
    }

    #[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(default)]
    struct Demo {
        on: bool,
        part: DemoPart,
    }

    #[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(default)]
    struct DemoPart {
        speed: f64,
        name: String,
        list: Vec<u32>,
    }

    #[test]
    fn an_edited_document_keeps_its_comments_and_changes_only_what_changed() {
        let text =
            "# header\non = false   # the switch\n\n[part]\n# speed\nspeed = 1.5   # mm/s\nlist = [\n  1,\n  2,\n]\n";
        let old: Demo = parse_toml(text, "d.toml").unwrap();
        let mut new = old.clone();
        new.part.speed = 2.25;
        new.part.name = "x".into();
        new.part.list[1] = 7;
        let c = changes(&old, &new).unwrap();
        let keys: Vec<&str> = c.iter().map(|c| c.key.as_str()).collect();
        assert_eq!(keys, ["part.speed", "part.name", "part.list[1]"]);
        assert_eq!(c[0].text(), "part.speed: 1.5 → 2.25");
        assert_eq!(c[1].text(), "part.name: \"\" → \"x\"");
        let edited = edit_document(text, &old, &new, "d.toml").unwrap();
        assert_eq!(
            edited,
            "# header\non = false   # the switch\n\n[part]\n# speed\nspeed = 2.25   # mm/s\nlist = [\n  1,\n  7,\n]\nname = \"x\"\n"
        );
        assert_eq!(parse_toml::<Demo>(&edited, "d.toml").unwrap(), new);
        assert!(changes(&new, &new).unwrap().is_empty());
        // A key the file leaves to its default, in a table the file does not have.
        let edited = edit_document("on = true\n", &Demo { on: true, ..old.clone() }, &new, "d.toml").unwrap();
        assert_eq!(parse_toml::<Demo>(&edited, "d.toml").unwrap(), new);
    }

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
