//! Statistical process control for the station's measurements: X̄ charts of subgroup means with
//! limits from an in-control baseline, and the Western Electric rules. Pure functions.
//!
//! Subgroups are `n` consecutive values. The centre line is the mean of the baseline subgroups'
//! means and σ of a subgroup mean is the pooled within-subgroup standard deviation over √n (the
//! textbook X̄-chart with the baseline as phase I); zones A/B/C are 3/2/1 σ from the centre.

/// A Western Electric rule (AT&T Statistical Quality Control Handbook, 1956).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum WeRule {
    /// One point beyond 3 σ.
    BeyondThree,
    /// Two of three consecutive points beyond 2 σ on the same side.
    TwoOfThreeBeyondTwo,
    /// Four of five consecutive points beyond 1 σ on the same side.
    FourOfFiveBeyondOne,
    /// Eight consecutive points on the same side of the centre.
    EightOnOneSide,
}

impl WeRule {
    pub fn as_str(self) -> &'static str {
        match self {
            WeRule::BeyondThree => "1 point beyond 3σ",
            WeRule::TwoOfThreeBeyondTwo => "2 of 3 beyond 2σ",
            WeRule::FourOfFiveBeyondOne => "4 of 5 beyond 1σ",
            WeRule::EightOnOneSide => "8 on one side",
        }
    }
}

/// A point that completes a rule's pattern.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Violation {
    pub index: usize,
    pub rule: WeRule,
}

/// Centre line and σ of the plotted statistic.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    pub centre: f64,
    pub sigma: f64,
}

impl Limits {
    pub fn upper(&self) -> f64 {
        self.centre + 3.0 * self.sigma
    }
    pub fn lower(&self) -> f64 {
        self.centre - 3.0 * self.sigma
    }
}

/// Means of consecutive subgroups of `n` values (an incomplete last subgroup is left out).
pub fn subgroup_means(values: &[f64], n: usize) -> Vec<f64> {
    values.chunks_exact(n.max(1)).map(|g| g.iter().sum::<f64>() / g.len() as f64).collect()
}

/// X̄-chart limits from the first `baseline` subgroups of `n` values; None with fewer than two
/// subgroups or no spread.
pub fn xbar_limits(values: &[f64], n: usize, baseline: usize) -> Option<Limits> {
    let n = n.max(2);
    let groups: Vec<&[f64]> = values.chunks_exact(n).take(baseline.max(2)).collect();
    if groups.len() < 2 {
        return None;
    }
    let means: Vec<f64> = groups.iter().map(|g| g.iter().sum::<f64>() / n as f64).collect();
    let centre = means.iter().sum::<f64>() / means.len() as f64;
    let pooled_var = groups
        .iter()
        .zip(&means)
        .map(|(g, m)| g.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1) as f64)
        .sum::<f64>()
        / groups.len() as f64;
    let sigma = pooled_var.sqrt() / (n as f64).sqrt();
    (sigma > 0.0 && sigma.is_finite()).then_some(Limits { centre, sigma })
}

/// X̄-chart limits for subgroups of `n` from an in-control baseline known beforehand (the
/// calibration campaign): its mean, and the standard deviation `sd` of one value; None without
/// spread.
pub fn baseline_limits(mean: f64, sd: f64, n: usize) -> Option<Limits> {
    let sigma = sd / (n.max(1) as f64).sqrt();
    (sigma > 0.0 && sigma.is_finite() && mean.is_finite()).then_some(Limits { centre: mean, sigma })
}

/// The points at which a Western Electric rule is met (each point once, for its first rule).
pub fn western_electric(points: &[f64], l: Limits) -> Vec<Violation> {
    let z: Vec<f64> = points.iter().map(|p| (p - l.centre) / l.sigma).collect();
    let mut out = Vec::new();
    for i in 0..z.len() {
        let window = |len: usize| &z[i + 1 - len.min(i + 1)..=i];
        let side = z[i].signum();
        let same_side_beyond = |w: &[f64], k: f64| w.iter().filter(|v| v.signum() == side && v.abs() > k).count();
        let rule = if z[i].abs() > 3.0 {
            Some(WeRule::BeyondThree)
        } else if i >= 2 && z[i].abs() > 2.0 && same_side_beyond(window(3), 2.0) >= 2 {
            Some(WeRule::TwoOfThreeBeyondTwo)
        } else if i >= 4 && z[i].abs() > 1.0 && same_side_beyond(window(5), 1.0) >= 4 {
            Some(WeRule::FourOfFiveBeyondOne)
        } else if i >= 7 && side != 0.0 && window(8).iter().all(|v| v.signum() == side) {
            Some(WeRule::EightOnOneSide)
        } else {
            None
        };
        if let Some(rule) = rule {
            out.push(Violation { index: i, rule });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const L: Limits = Limits { centre: 10.0, sigma: 1.0 };

    #[test]
    fn each_rule_on_a_hand_made_sequence() {
        // Alternating around the centre within 1σ: in control.
        let calm: Vec<f64> = (0..20).map(|i| if i % 2 == 0 { 10.5 } else { 9.5 }).collect();
        assert!(western_electric(&calm, L).is_empty());
        let mut s = calm.clone();
        s[7] = 13.2;
        assert_eq!(western_electric(&s, L), vec![Violation { index: 7, rule: WeRule::BeyondThree }]);
        let mut s = calm.clone();
        s[4] = 12.3;
        s[6] = 12.5; // 2 of 3 (4, 5, 6) above 2σ
        assert_eq!(western_electric(&s, L), vec![Violation { index: 6, rule: WeRule::TwoOfThreeBeyondTwo }]);
        let mut s = calm.clone();
        for (k, v) in [(10, 11.4), (11, 11.2), (12, 9.5), (13, 11.6), (14, 11.3)] {
            s[k] = v;
        }
        assert_eq!(western_electric(&s, L), vec![Violation { index: 14, rule: WeRule::FourOfFiveBeyondOne }]);
        let mut s = calm.clone();
        s[4] = 9.5;
        for v in &mut s[5..13] {
            *v = 10.4;
        }
        assert_eq!(western_electric(&s, L), vec![Violation { index: 12, rule: WeRule::EightOnOneSide }]);
    }

    #[test]
    fn limits_from_a_known_baseline_shrink_with_the_subgroup() {
        // σ of one value 0.010 mm, subgroups of 4: σ(mean) = 0.005, limits 5.000 ± 0.015.
        let l = baseline_limits(5.0, 0.010, 4).unwrap();
        assert!(
            (l.sigma - 0.005).abs() < 1e-15 && (l.upper() - 5.015).abs() < 1e-12 && (l.lower() - 4.985).abs() < 1e-12
        );
        assert!(baseline_limits(5.0, 0.0, 4).is_none() && baseline_limits(f64::NAN, 0.01, 4).is_none());
    }

    #[test]
    fn limits_come_from_the_baseline_subgroups() {
        // Subgroups (1, 3) and (5, 7): means 2 and 6, centre 4; within sd √2 each, σ(mean) = √2/√2 = 1.
        let l = xbar_limits(&[1.0, 3.0, 5.0, 7.0, 100.0, 100.0], 2, 2).unwrap();
        assert!((l.centre - 4.0).abs() < 1e-12 && (l.sigma - 1.0).abs() < 1e-12, "{l:?}");
        assert_eq!(subgroup_means(&[1.0, 3.0, 5.0, 7.0, 9.0], 2), vec![2.0, 6.0]);
        assert!(xbar_limits(&[1.0, 1.0, 1.0, 1.0], 2, 2).is_none(), "no spread, no limits");
    }
}
