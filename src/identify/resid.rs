//! Residual analysis as MATLAB's `resid`: the autocorrelation of a model's residuals and their
//! cross-correlation with past inputs, each with its 99 % confidence band, and portmanteau tests
//! at the 1 % level that decide whether the residuals look white and independent of the input.
//!
//! With sample correlations r_e(tau) = R_e(tau) / R_e(0) of the residuals and r_eu(tau) =
//! R_eu(tau) / sqrt(R_e(0) R_u(0)) of residuals against the input tau samples earlier (both
//! signals mean-removed, R(tau) = (1/N) sum_t a(t) b(t - tau)), and M lags (MATLAB's default 25):
//!
//! - whiteness: the Ljung-Box statistic Q = N (N + 2) sum_{tau=1..M} r_e(tau)^2 / (N - tau),
//!   chi-square with M degrees of freedom for white residuals (Ljung and Box, Biometrika 65, 1978);
//! - independence: zeta = N r^T P^-1 r with r = (r_eu(0), ..., r_eu(M)) and P the covariance of
//!   sqrt(N) r when white residuals are independent of the input, P = R_e(0) R_u (Ljung, *System
//!   Identification*, 2nd ed., section 16.6, eqs. 16.64-16.66), chi-square with M + 1 degrees of
//!   freedom (fewer when the input's lagged copies are collinear).
//!
//! A model passes a test when its p-value is at least 0.01. Counting lags outside the band instead
//! would fail white residuals often: with 25 + 26 lags at 1 % each, about 40 % of white records
//! have one lag outside.
//!
//! The band drawn for r_e is +-z sqrt(1/N), for r_eu(tau) +-z sqrt(sum_k r_e(k) r_u(k) / N) (the
//! variance of r_eu when the residuals are independent of the input), z = 2.5758 (the normal
//! 99.5 % quantile).

use nalgebra::DMatrix;
use serde::Serialize;
use statrs::distribution::{ChiSquared, ContinuousCDF, Normal};

/// Lags MATLAB's `resid` shows by default.
pub const DEFAULT_LAGS: usize = 25;
/// The level of the tests and of the band.
pub const ALPHA: f64 = 0.01;

/// One portmanteau test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Test {
    pub statistic: f64,
    pub dof: usize,
    pub p_value: f64,
    /// p >= 0.01.
    pub pass: bool,
}

/// The residual analysis of one model on one record.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Analysis {
    pub samples: usize,
    pub lags: usize,
    /// r_e(0..=M) (r_e(0) = 1).
    pub autocorrelation: Vec<f64>,
    /// r_eu(0..=M): residuals against the input tau samples earlier.
    pub cross_correlation: Vec<f64>,
    /// Half-width of the 99 % band of r_e.
    pub auto_band: f64,
    /// Half-width of the 99 % band of r_eu.
    pub cross_band: f64,
    /// Ljung-Box on r_e(1..=M).
    pub whiteness: Test,
    /// The chi-square test on r_eu(0..=M); `None` when the input is constant over the residuals'
    /// samples (nothing to correlate with).
    pub independence: Option<Test>,
}

impl Analysis {
    pub fn pass(&self) -> bool {
        self.whiteness.pass && self.independence.is_none_or(|t| t.pass)
    }
}

fn centred(v: &[f64]) -> Vec<f64> {
    let m = v.iter().sum::<f64>() / v.len() as f64;
    v.iter().map(|x| x - m).collect()
}

/// R(tau) = (1/N) sum_t a(t) b(t - tau), tau = 0..=m.
fn covariance(a: &[f64], b: &[f64], m: usize) -> Vec<f64> {
    let n = a.len();
    (0..=m)
        .map(|tau| (tau..n).map(|t| a[t] * b[t - tau]).sum::<f64>() / n as f64)
        .collect()
}

/// Chi-square upper tail P(X >= x) with `dof` degrees of freedom.
fn upper_tail(x: f64, dof: usize) -> f64 {
    if dof == 0 {
        return 1.0;
    }
    match ChiSquared::new(dof as f64) {
        Ok(c) => c.sf(x),
        Err(_) => f64::NAN,
    }
}

fn test(statistic: f64, dof: usize) -> Test {
    let p_value = upper_tail(statistic, dof);
    Test {
        statistic,
        dof,
        p_value,
        pass: p_value >= ALPHA,
    }
}

/// Analyses residuals `e` against the inputs `u` aligned with them (`u[t]` is the input at the
/// sample of `e[t]`), with `lags` lags (fewer when the record is short: at most N / 4).
/// `None` for fewer than 8 samples or constant residuals.
pub fn analyse(e: &[f64], u: &[f64], lags: usize) -> Option<Analysis> {
    let n = e.len();
    if n < 8 || u.len() != n {
        return None;
    }
    let m = lags.min(n / 4).max(1);
    let e = centred(e);
    let u = centred(u);
    let re = covariance(&e, &e, m);
    let ru = covariance(&u, &u, m);
    if !(re[0] > 0.0 && re[0].is_finite() && ru[0].is_finite()) {
        return None;
    }
    let excited = ru[0] > 0.0;
    let rho_e: Vec<f64> = re.iter().map(|v| v / re[0]).collect();
    let rho_u: Vec<f64> = if excited {
        ru.iter().map(|v| v / ru[0]).collect()
    } else {
        vec![0.0; m + 1]
    };
    let scale = (re[0] * ru[0]).sqrt();
    let cross: Vec<f64> = if excited {
        covariance(&e, &u, m).iter().map(|v| v / scale).collect()
    } else {
        vec![0.0; m + 1]
    };
    let nf = n as f64;

    let q = nf
        * (nf + 2.0)
        * (1..=m)
            .map(|tau| rho_e[tau].powi(2) / (nf - tau as f64))
            .sum::<f64>();

    // The independence test regresses the residuals on the M + 1 lagged inputs over the rows
    // where all are measured: zeta = e^T U (U^T U)^+ U^T e / sigma^2 is Ljung's N r^T P^-1 r with
    // P = R_e(0) R_u for white residuals, computed on the data themselves so that a slowly varying
    // input (a step, whose lagged copies are nearly collinear) keeps an exact chi-square with
    // rank(U) degrees of freedom.
    let rows = n - m;
    let mut g = DMatrix::<f64>::zeros(m + 1, m + 1);
    let mut b = vec![0.0; m + 1];
    let mut ee = 0.0;
    for t in m..n {
        ee += e[t] * e[t];
        for i in 0..=m {
            let ui = u[t - i];
            b[i] += ui * e[t];
            for j in i..=m {
                g[(i, j)] += ui * u[t - j];
            }
        }
    }
    for i in 0..=m {
        for j in 0..i {
            g[(i, j)] = g[(j, i)];
        }
    }
    let sigma2 = ee / rows as f64;
    let eig = g.symmetric_eigen();
    let lmax = eig.eigenvalues.iter().fold(0.0f64, |a, &v| a.max(v));
    let mut zeta = 0.0;
    let mut rank = 0;
    for (i, &lam) in eig.eigenvalues.iter().enumerate() {
        if lam > 1e-10 * lmax && lam > 0.0 {
            let proj: f64 = eig
                .eigenvectors
                .column(i)
                .iter()
                .zip(&b)
                .map(|(v, r)| v * r)
                .sum();
            zeta += proj * proj / lam;
            rank += 1;
        }
    }
    if sigma2 > 0.0 {
        zeta /= sigma2;
    }
    // MATLAB's band for r_eu: its standard deviation sum_k r_e(k) r_u(k) / N when the residuals
    // are independent of the input.
    let p00: f64 = rho_e[0] * rho_u[0] + 2.0 * (1..=m).map(|k| rho_e[k] * rho_u[k]).sum::<f64>();
    let z = Normal::new(0.0, 1.0)
        .map(|d| d.inverse_cdf(1.0 - ALPHA / 2.0))
        .unwrap_or(2.575_829_303_548_901);
    Some(Analysis {
        samples: n,
        lags: m,
        autocorrelation: rho_e,
        cross_correlation: cross,
        auto_band: z / nf.sqrt(),
        cross_band: z * (p00.max(0.0) / nf).sqrt(),
        whiteness: test(q, m),
        independence: excited.then(|| test(zeta, rank)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chi_square_tail_by_hand() {
        // 2 degrees of freedom: P(X >= x) = exp(-x / 2).
        assert!((upper_tail(3.0, 2) - (-1.5f64).exp()).abs() < 1e-12);
    }
}
