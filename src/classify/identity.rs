//! The identity of a set of criteria: a canonical text of every value that decides a verdict or a
//! category, and its fingerprint (the first 12 hex digits of the text's SHA-256). Two stations
//! whose fingerprints agree classify alike; a category number means something only together with
//! the fingerprint it was given under.

use super::{BumpCriteria, CategoryCuts, Criteria, HoleCriteria, SizeCriteria};
use sha2::{Digest, Sha256};

/// The fingerprint of cubes whose criteria cannot be proven (classified before criteria were
/// recorded, by a run whose criteria file has changed since).
pub const UNKNOWN_CRITERIA: &str = "unknown";

/// Criteria in their canonical form, with the fingerprint of that form.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CriteriaIdentity {
    /// 12 lowercase hex digits.
    pub fingerprint: String,
    pub categories: usize,
    /// One `key = value` line per deciding value, in a fixed order (numbers in their shortest
    /// round-trip form): what the record keeps, once per fingerprint.
    pub text: String,
}

fn list(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| format!("{x:?}")).collect();
    format!("[{}]", items.join(", "))
}

impl Criteria {
    /// The canonical text and its fingerprint. Every field is named here (a new field that is not
    /// added to the text does not compile).
    pub fn identity(&self) -> CriteriaIdentity {
        let Criteria {
            hole: HoleCriteria { nominal_mm: hole_nominal, reinspect_mm: hole_reinspect, defect_mm: hole_defect },
            size: SizeCriteria { nominal_mm: size_nominal, reinspect_mm: size_reinspect },
            bump: BumpCriteria { reinspect: bump_reinspect, defect: bump_defect },
            categories:
                CategoryCuts { x_face_u_cuts_mm, x_face_v_cuts_mm, y_face_u_cuts_mm, y_face_v_cuts_mm, xy_limit_mm },
        } = self;
        let text = format!(
            "# cubeqc criteria 1\n\
             hole.nominal_mm = {hole_nominal:?}\n\
             hole.reinspect_mm = {hole_reinspect:?}\n\
             hole.defect_mm = {hole_defect:?}\n\
             size.nominal_mm = {size_nominal:?}\n\
             size.reinspect_mm = {size_reinspect:?}\n\
             bump.reinspect = {bump_reinspect:?}\n\
             bump.defect = {bump_defect:?}\n\
             categories.x_face_u_cuts_mm = {}\n\
             categories.x_face_v_cuts_mm = {}\n\
             categories.y_face_u_cuts_mm = {}\n\
             categories.y_face_v_cuts_mm = {}\n\
             categories.xy_limit_mm = {xy_limit_mm:?}\n",
            list(x_face_u_cuts_mm),
            list(x_face_v_cuts_mm),
            list(y_face_u_cuts_mm),
            list(y_face_v_cuts_mm),
        );
        let digest = Sha256::digest(text.as_bytes());
        let fingerprint: String = digest.iter().take(6).map(|b| format!("{b:02x}")).collect();
        CriteriaIdentity { fingerprint, categories: self.categories.count(), text }
    }

    /// Criteria from their canonical text (it is TOML: a comment line, then dotted keys), as
    /// the record and the central database keep them.
    pub fn from_canonical(text: &str) -> Result<Self, String> {
        let c: Criteria = toml::from_str(text).map_err(|e| e.message().to_string())?;
        c.validate("the recorded criteria").map_err(|e| e.to_string())?;
        Ok(c)
    }

    /// The fingerprint alone.
    pub fn fingerprint(&self) -> String {
        self.identity().fingerprint
    }
}

/// The range of a group along one axis: `lo–hi mm`, open at the ends.
fn range(cuts: &[f64], i: usize) -> String {
    match (i.checked_sub(1).and_then(|k| cuts.get(k)), cuts.get(i)) {
        (None, Some(hi)) => format!("≤ {hi} mm"),
        (Some(lo), Some(hi)) => format!("{lo}–{hi} mm"),
        (Some(lo), None) => format!("> {lo} mm"),
        (None, None) => "any".into(),
    }
}

impl CategoryCuts {
    /// What a category stands for, in words: the Z hole's axis and each face's hole ranges in its
    /// face frame (u, v in mm from the edges); none outside 1 ‥ count.
    pub fn describe(&self, category: usize) -> Option<String> {
        let (axis, gx, gy) = self.decompose(category)?;
        let face = |g: usize, u: &[f64], v: &[f64]| {
            let (iu, iv) = (g / (v.len() + 1), g % (v.len() + 1));
            format!("u {}, v {}", range(u, iu), range(v, iv))
        };
        Some(format!(
            "Z hole along axis {axis}; X face {}; Y face {}",
            face(gx, &self.x_face_u_cuts_mm, &self.x_face_v_cuts_mm),
            face(gy, &self.y_face_u_cuts_mm, &self.y_face_v_cuts_mm)
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_papers_criteria_have_one_fingerprint_and_any_changed_cut_another() {
        let paper = Criteria::default();
        let id = paper.identity();
        assert_eq!(id.fingerprint.len(), 12);
        assert!(id.fingerprint.chars().all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase()));
        assert_eq!(id.categories, 48);
        // The text is what is hashed: the digest of the same bytes computed here.
        let d = Sha256::digest(id.text.as_bytes());
        assert_eq!(&id.fingerprint[..2], &format!("{:02x}", d[0]));
        assert!(id.text.contains("hole.nominal_mm = 2.92\n"), "{}", id.text);
        assert!(id.text.contains("categories.x_face_u_cuts_mm = [2.92]\n"), "{}", id.text);
        let mut other = paper.clone();
        other.categories.y_face_v_cuts_mm = vec![2.5, 3.3];
        assert_ne!(other.fingerprint(), id.fingerprint);
        let mut size = paper.clone();
        size.size.reinspect_mm = 0.116;
        assert_ne!(size.fingerprint(), id.fingerprint);
        assert_eq!(paper.clone().fingerprint(), id.fingerprint, "the same values, the same fingerprint");
        // The text reads back as the same criteria.
        assert_eq!(Criteria::from_canonical(&other.identity().text).unwrap(), other);
    }

    #[test]
    fn category_44_means_different_holes_under_48_and_243_categories() {
        // 48: (44 − 1) = 2·16 + 2·4 + 3 → axis 2, X group 2, Y group 3.
        let paper = CategoryCuts::quadrants(2.92);
        assert_eq!(
            paper.describe(44).unwrap(),
            "Z hole along axis 2; X face u > 2.92 mm, v ≤ 2.92 mm; Y face u > 2.92 mm, v > 2.92 mm"
        );
        // 243 (two cuts per axis): 43 = 0·81 + 4·9 + 7 → axis 0, X group 4 (middle, middle), Y group 7.
        let nine = CategoryCuts {
            x_face_u_cuts_mm: vec![2.6, 3.2],
            x_face_v_cuts_mm: vec![2.6, 3.2],
            y_face_u_cuts_mm: vec![2.6, 3.2],
            y_face_v_cuts_mm: vec![2.6, 3.2],
            xy_limit_mm: 0.35,
        };
        assert_eq!(nine.count(), 243);
        assert_eq!(
            nine.describe(44).unwrap(),
            "Z hole along axis 0; X face u 2.6–3.2 mm, v 2.6–3.2 mm; Y face u > 3.2 mm, v 2.6–3.2 mm"
        );
        assert_eq!(nine.describe(244), None);
    }
}
