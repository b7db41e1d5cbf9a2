//! The statistics of a comparison: Welch's t-test, Cohen's d, and the Mann–Whitney U test.
//!
//! Written out here (with statrs only for the t and normal distributions) so that each step
//! can be checked against its textbook definition; the unit tests hold reference values
//! computed independently with scipy 1.17.

use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

/// The direction a one-tailed test looks in: is the first sample smaller, or larger?
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tail {
    Less,
    Greater,
}

pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// The sample standard deviation; NaN for fewer than two values.
pub fn sd(x: &[f64]) -> f64 {
    if x.len() > 1 {
        variance(x).sqrt()
    } else {
        f64::NAN
    }
}

/// The mean (NaN for no values) and the sample standard deviation.
pub fn mean_sd(x: &[f64]) -> (f64, f64) {
    (mean(x), sd(x))
}

/// The sample variance (n − 1 in the denominator).
pub fn variance(x: &[f64]) -> f64 {
    let m = mean(x);
    x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Welch {
    pub t: f64,
    pub df: f64,
    /// One-tailed p-value in the requested direction.
    pub p: f64,
}

/// Welch's unequal-variances t-test of `x` against `y`.
pub fn welch(x: &[f64], y: &[f64], tail: Tail) -> Option<Welch> {
    if x.len() < 2 || y.len() < 2 {
        return None;
    }
    let (vx, vy) = (variance(x) / x.len() as f64, variance(y) / y.len() as f64);
    let se = (vx + vy).sqrt();
    if se == 0.0 {
        return None;
    }
    let t = (mean(x) - mean(y)) / se;
    let df =
        (vx + vy).powi(2) / (vx * vx / (x.len() as f64 - 1.0) + vy * vy / (y.len() as f64 - 1.0));
    let dist = StudentsT::new(0.0, 1.0, df).ok()?;
    let p = match tail {
        Tail::Less => dist.cdf(t),
        Tail::Greater => dist.sf(t),
    };
    Some(Welch { t, df, p })
}

/// Cohen's d of `x` against `y`, with the pooled standard deviation.
pub fn cohen_d(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() < 2 || y.len() < 2 {
        return None;
    }
    let (nx, ny) = (x.len() as f64, y.len() as f64);
    let pooled = (((nx - 1.0) * variance(x) + (ny - 1.0) * variance(y)) / (nx + ny - 2.0)).sqrt();
    (pooled > 0.0).then(|| (mean(x) - mean(y)) / pooled)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MannWhitney {
    /// U of the first sample.
    pub u: f64,
    /// One-tailed p-value, normal approximation with the tie correction and a continuity
    /// correction (scipy's `method="asymptotic"`).
    pub p: f64,
}

/// The Mann–Whitney U test of `x` against `y`.
pub fn mann_whitney(x: &[f64], y: &[f64], tail: Tail) -> Option<MannWhitney> {
    if x.is_empty() || y.is_empty() {
        return None;
    }
    let (n1, n2) = (x.len() as f64, y.len() as f64);
    let n = n1 + n2;
    let mut all: Vec<(f64, bool)> = x
        .iter()
        .map(|v| (*v, true))
        .chain(y.iter().map(|v| (*v, false)))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Mid-ranks, and the tie term sum(t³ − t).
    let (mut r1, mut ties) = (0.0, 0.0);
    let mut i = 0;
    while i < all.len() {
        let j = (i..all.len())
            .find(|&j| all[j].0 != all[i].0)
            .unwrap_or(all.len());
        let rank = (i + j + 1) as f64 / 2.0;
        r1 += rank * all[i..j].iter().filter(|e| e.1).count() as f64;
        let t = (j - i) as f64;
        ties += t * t * t - t;
        i = j;
    }
    let u1 = r1 - n1 * (n1 + 1.0) / 2.0;
    let u = match tail {
        Tail::Greater => u1,
        Tail::Less => n1 * n2 - u1,
    };
    let mu = n1 * n2 / 2.0;
    let sigma = (n1 * n2 / 12.0 * ((n + 1.0) - ties / (n * (n - 1.0)))).sqrt();
    if sigma == 0.0 {
        return None;
    }
    let z = (u - mu - 0.5) / sigma;
    let p = Normal::new(0.0, 1.0).ok()?.sf(z);
    Some(MannWhitney { u: u1, p })
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: [f64; 12] = [48., 52., 61., 39., 45., 50., 58., 47., 44., 53., 49., 60.];
    const B: [f64; 11] = [41., 38., 45., 36., 47., 40., 43., 39., 42., 44., 37.];
    const C: [f64; 10] = [1., 2., 2., 3., 3., 3., 4., 5., 5., 6.];
    const E: [f64; 11] = [2., 3., 4., 4., 5., 6., 6., 7., 7., 8., 8.];

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }

    #[test]
    fn welch_matches_scipy() {
        // scipy.stats.ttest_ind(A, B, equal_var=False, alternative='greater')
        let w = welch(&A, &B, Tail::Greater).unwrap();
        close(w.t, 4.28622569888083);
        close(w.df, 16.843665027805912);
        close(w.p, 0.0002545968374978063);
        let w = welch(&B, &A, Tail::Less).unwrap();
        close(w.t, -4.28622569888083);
        close(w.p, 0.0002545968374978063);
        let w = welch(&C, &E, Tail::Less).unwrap();
        close(w.t, -2.6110935797118295);
        close(w.df, 18.616218807789778);
        close(w.p, 0.008680796589221839);
    }

    #[test]
    fn cohen_d_matches_numpy() {
        close(cohen_d(&A, &B).unwrap(), 1.7430661108466072);
    }

    #[test]
    fn mann_whitney_matches_scipy() {
        // scipy.stats.mannwhitneyu(A, B, alternative='greater', method='asymptotic')
        let m = mann_whitney(&A, &B, Tail::Greater).unwrap();
        close(m.u, 120.0);
        close(m.p, 0.0004904371120221565);
        // With ties: mannwhitneyu(C, E, alternative='less', method='asymptotic')
        let m = mann_whitney(&C, &E, Tail::Less).unwrap();
        close(m.u, 23.5);
        close(m.p, 0.013794764262559246);
    }

    #[test]
    fn degenerate_samples_give_no_test() {
        assert!(welch(&[1.0], &B, Tail::Less).is_none());
        assert!(welch(&[2.0, 2.0], &[2.0, 2.0], Tail::Less).is_none());
        assert!(cohen_d(&[2.0, 2.0], &[2.0, 2.0]).is_none());
    }
}
