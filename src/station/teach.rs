//! `cubeqc arm teach NAME`: a pose the arm stands in, written into the station configuration under
//! its key, with every comment and every other line of the file kept as it was.
//!
//! Names are the configuration's keys: `robot.pick_pose`, `robot.standby_pose`,
//! `robot.reinspect_pose`, `robot.nest_pose` and `loader.place_pose`, `loader.standby_pose`,
//! `loader.hover_pose`, `loader.nest_pose` take the whole tool pose (x, y, z mm; roll, pitch, yaw rad);
//! `robot.box_origin_mm` the position (x, y, z) of slot 1; `loader.origin_mm` the centre (x, y)
//! of the input box's column 1, row 1; `loader.layer_pick_z_mm.N` the pick height (z) of layer N,
//! the top layer 1.

use thiserror::Error;

/// Which arm a name belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arm {
    /// The sorting arm (`[robot]`).
    Sorting,
    /// The loading arm (`[loader]`).
    Loading,
}

impl Arm {
    pub fn section(self) -> &'static str {
        match self {
            Arm::Sorting => "robot",
            Arm::Loading => "loader",
        }
    }
}

/// What part of the pose a key takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// x, y, z, roll, pitch, yaw.
    Pose,
    /// x, y, z.
    Position,
    /// x, y.
    Plane,
    /// z of one entry of a list (0-based).
    Height(usize),
}

/// A key that can be taught.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Target {
    pub arm: Arm,
    pub key: &'static str,
    pub part: Part,
}

const KEYS: [(Arm, &str, Part); 10] = [
    (Arm::Sorting, "pick_pose", Part::Pose),
    (Arm::Sorting, "standby_pose", Part::Pose),
    (Arm::Sorting, "reinspect_pose", Part::Pose),
    (Arm::Sorting, "nest_pose", Part::Pose),
    (Arm::Sorting, "box_origin_mm", Part::Position),
    (Arm::Loading, "place_pose", Part::Pose),
    (Arm::Loading, "standby_pose", Part::Pose),
    (Arm::Loading, "hover_pose", Part::Pose),
    (Arm::Loading, "nest_pose", Part::Pose),
    (Arm::Loading, "origin_mm", Part::Plane),
];

#[derive(Debug, Error, PartialEq)]
pub enum TeachError {
    #[error("{0:?} is not a pose the arms are taught: one of {names}", names = names())]
    UnknownName(String),
    #[error("{path}: {message}")]
    File { path: String, message: String },
}

fn names() -> String {
    let mut v: Vec<String> = KEYS.iter().map(|(a, k, _)| format!("{}.{k}", a.section())).collect();
    v.push("loader.layer_pick_z_mm.N".into());
    v.join(", ")
}

impl Target {
    /// Parses `robot.pick_pose`, `loader.layer_pick_z_mm.2`, ….
    pub fn parse(name: &str) -> Result<Self, TeachError> {
        let unknown = || TeachError::UnknownName(name.to_string());
        if let Some(n) = name.strip_prefix("loader.layer_pick_z_mm.") {
            let layer: usize = n.parse().ok().filter(|l| *l >= 1).ok_or_else(unknown)?;
            return Ok(Target { arm: Arm::Loading, key: "layer_pick_z_mm", part: Part::Height(layer - 1) });
        }
        let (section, key) = name.split_once('.').ok_or_else(unknown)?;
        KEYS.iter()
            .find(|(a, k, _)| a.section() == section && *k == key)
            .map(|&(arm, key, part)| Target { arm, key, part })
            .ok_or_else(unknown)
    }

    pub fn name(&self) -> String {
        match self.part {
            Part::Height(i) => format!("{}.{}.{}", self.arm.section(), self.key, i + 1),
            _ => format!("{}.{}", self.arm.section(), self.key),
        }
    }

    /// The values this key takes from `pose`.
    pub fn values(&self, pose: [f32; 6]) -> Vec<f32> {
        match self.part {
            Part::Pose => pose.to_vec(),
            Part::Position => pose[..3].to_vec(),
            Part::Plane => pose[..2].to_vec(),
            Part::Height(_) => vec![pose[2]],
        }
    }
}

/// Rounded for the file: 0.01 mm and 0.0001 rad are finer than the arm repeats.
fn rounded(v: f32, angle: bool) -> f64 {
    let scale = if angle { 1e4 } else { 1e2 };
    (v as f64 * scale).round() / scale
}

/// The configuration text with `target` set from `pose`; the text it had before (None: the key
/// was not in the file). The key's trailing comment and every other line stay.
pub fn apply(text: &str, path: &str, target: &Target, pose: [f32; 6]) -> Result<(String, Option<String>), TeachError> {
    let file_err = |message: String| TeachError::File { path: path.to_string(), message };
    let mut doc: toml_edit::DocumentMut = text.parse().map_err(|e: toml_edit::TomlError| file_err(e.to_string()))?;
    let section = target.arm.section();
    if !doc.contains_key(section) {
        doc.insert(section, toml_edit::Item::Table(toml_edit::Table::new()));
    }
    let table = doc[section].as_table_like_mut().ok_or_else(|| file_err(format!("[{section}] is not a table")))?;
    let values = target.values(pose);
    let angle = |i: usize| matches!(target.part, Part::Pose) && i >= 3;
    let before = table.get(target.key).and_then(|i| i.as_value()).map(|v| {
        let mut v = v.clone();
        v.decor_mut().clear();
        v.to_string()
    });
    let new_value: toml_edit::Value = match target.part {
        Part::Height(layer) => {
            let arr = table.get(target.key).and_then(|i| i.as_array()).ok_or_else(|| {
                file_err(format!("{section}.{} is not in the file: list every layer first", target.key))
            })?;
            if layer >= arr.len() {
                return Err(file_err(format!(
                    "{section}.{} lists {} layers; layer {} is not among them",
                    target.key,
                    arr.len(),
                    layer + 1
                )));
            }
            let mut arr = arr.clone();
            arr.replace(layer, rounded(values[0], false));
            toml_edit::Value::Array(arr)
        }
        _ => {
            let mut arr = toml_edit::Array::new();
            for (i, v) in values.iter().enumerate() {
                arr.push(rounded(*v, angle(i)));
            }
            toml_edit::Value::Array(arr)
        }
    };
    // Keep the old value's decoration (the spacing and the comment after it).
    let mut new_value = new_value;
    if let Some(old) = table.get(target.key).and_then(|i| i.as_value()) {
        *new_value.decor_mut() = old.decor().clone();
    }
    table.insert(target.key, toml_edit::Item::Value(new_value));
    Ok((doc.to_string(), before))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = "# the station\n[robot]\nenabled = true\npick_pose = [1.0, 2.0, 3.0, 3.14159265, 0.0, 0.0]   # over the pick\n\n[loader]\nlayer_pick_z_mm = [60.0, 49.5] # top first\n";

    #[test]
    fn a_taught_pose_replaces_its_key_and_keeps_every_comment() {
        let t = Target::parse("robot.pick_pose").unwrap();
        let (text, before) =
            apply(TEXT, "s.toml", &t, [330.256, -120.0, 61.5, std::f32::consts::PI, 0.001, -0.5]).unwrap();
        assert_eq!(before.as_deref(), Some("[1.0, 2.0, 3.0, 3.14159265, 0.0, 0.0]"));
        assert!(text.contains("pick_pose = [330.26, -120.0, 61.5, 3.1416, 0.001, -0.5]   # over the pick\n"), "{text}");
        assert!(text.starts_with("# the station\n[robot]\nenabled = true\n"), "{text}");
        assert!(text.contains("layer_pick_z_mm = [60.0, 49.5] # top first"), "{text}");
    }

    #[test]
    fn a_layer_height_takes_z_alone_and_an_absent_layer_is_named() {
        let t = Target::parse("loader.layer_pick_z_mm.2").unwrap();
        let (text, _) = apply(TEXT, "s.toml", &t, [0.0, 0.0, 48.25, 0.0, 0.0, 0.0]).unwrap();
        assert!(text.contains("layer_pick_z_mm = [60.0, 48.25] # top first"), "{text}");
        let t = Target::parse("loader.layer_pick_z_mm.3").unwrap();
        let e = apply(TEXT, "s.toml", &t, [0.0; 6]).unwrap_err().to_string();
        assert_eq!(e, "s.toml: loader.layer_pick_z_mm lists 2 layers; layer 3 is not among them");
    }

    #[test]
    fn names_are_the_configuration_keys() {
        assert_eq!(
            Target::parse("robot.box_origin_mm").unwrap().values([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
            vec![1.0, 2.0, 3.0]
        );
        assert_eq!(Target::parse("loader.origin_mm").unwrap().part, Part::Plane);
        let e = Target::parse("robot.pick").unwrap_err().to_string();
        assert!(e.starts_with("\"robot.pick\" is not a pose the arms are taught: one of robot.pick_pose,"), "{e}");
        assert!(Target::parse("loader.layer_pick_z_mm.0").is_err());
    }
}
