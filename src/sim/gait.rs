//! The gait reference (docs/model.md section 6): the normal knee-flexion curve over one gait cycle, made
//! periodic and interpolated to any time with a periodic cubic spline.
//!
//! Seam: a gait file's last row (100 %) is the same instant as the next cycle's first row (0 %),
//! yet the measured mean differs there by 0.43 deg. By default that closing row is dropped and the
//! spline runs periodically through 0..99 %, so the last interval (99 % -> next 0 %) absorbs the
//! mismatch; value, slope and curvature are continuous at the seam by construction. `Seam::Average`
//! instead moves the 0 % knot to the mean of the two rows.

use std::path::Path;

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, positive};

/// The shipped reference (data/knee_gait_reference.csv), in the binary so `track` works anywhere.
pub const EMBEDDED_CSV: &str = include_str!("../../data/knee_gait_reference.csv");

/// Where the embedded curve comes from; printed wherever it is used (CC BY 4.0 asks for it).
pub const CITATION: &str = "mean knee flexion of 24 young adults (48 limbs), overground, self-selected \
speed: Fukuchi CA, Fukuchi RK, Duarte M (2018) A public dataset of overground and treadmill walking \
kinematics and kinetics in healthy individuals. PeerJ 6:e4640, doi:10.7717/peerj.4640; data \
doi:10.6084/m9.figshare.5722711; licence CC BY 4.0";

/// Stride time of the embedded curve's group: 120 / 116.5 steps/min (data/knee_gait_reference.md).
pub const DEFAULT_STRIDE_TIME: f64 = 1.03;

/// What a reference file's first column holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    /// From the header ("time", "_s" -> time; "percent", "%" -> percent), else from the span
    /// (>= 50: percent).
    #[default]
    Auto,
    /// Percent of the gait cycle; the cycle is 100 % long.
    Percent,
    /// Seconds; the last row closes the cycle (it is the next cycle's first instant).
    Time,
}

/// How the closing row (the next cycle's first instant) is treated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Seam {
    /// Drop it; the spline closes from the last kept row to the first.
    #[default]
    Drop,
    /// Drop it and move the first knot to the mean of the first and closing rows.
    Average,
}

/// A cubic spline through (x_i, y_i), i = 0..n-1, with y(x + period) = y(x) and continuous first
/// and second derivatives everywhere, the seam included.
#[derive(Debug, Clone, PartialEq)]
pub struct PeriodicSpline {
    x: Vec<f64>,
    y: Vec<f64>,
    /// Second derivative at each knot.
    m: Vec<f64>,
    period: f64,
}

/// Solves the cyclic tridiagonal system
/// `sub[i] z[i-1] + diag[i] z[i] + sup[i] z[i+1] = rhs[i]` (indices mod n, n >= 3) by the
/// Sherman-Morrison correction of the Thomas algorithm: O(n), stable for diagonally dominant
/// systems such as the spline's. `None` if a pivot vanishes.
pub fn solve_cyclic_tridiagonal(
    sub: &DVector<f64>,
    diag: &DVector<f64>,
    sup: &DVector<f64>,
    rhs: &DVector<f64>,
) -> Option<DVector<f64>> {
    let n = diag.len();
    if n < 3 || sub.len() != n || sup.len() != n || rhs.len() != n {
        return None;
    }
    // A = T + u v^T with u = (gamma, 0.., alpha), v = (1, 0.., beta / gamma), where alpha and beta
    // are the corners A[n-1][0] and A[0][n-1].
    let alpha = sup[n - 1];
    let beta = sub[0];
    let gamma = -diag[0];
    let mut d = diag.clone();
    d[0] -= gamma;
    d[n - 1] -= alpha * beta / gamma;
    let thomas = |b: &DVector<f64>| -> Option<DVector<f64>> {
        let mut c = DVector::zeros(n);
        let mut z = DVector::zeros(n);
        let mut piv = d[0];
        if piv == 0.0 {
            return None;
        }
        z[0] = b[0] / piv;
        for i in 1..n {
            c[i] = sup[i - 1] / piv;
            piv = d[i] - sub[i] * c[i];
            if piv == 0.0 {
                return None;
            }
            z[i] = (b[i] - sub[i] * z[i - 1]) / piv;
        }
        for i in (0..n - 1).rev() {
            z[i] -= c[i + 1] * z[i + 1];
        }
        Some(z)
    };
    let y = thomas(rhs)?;
    let mut u = DVector::zeros(n);
    u[0] = gamma;
    u[n - 1] = alpha;
    let z = thomas(&u)?;
    let vy = y[0] + beta / gamma * y[n - 1];
    let vz = z[0] + beta / gamma * z[n - 1];
    let den = 1.0 + vz;
    if den == 0.0 {
        return None;
    }
    Some(y - z * (vy / den))
}

impl PeriodicSpline {
    /// `x` strictly increasing with `x[n-1] < x[0] + period`, n >= 3, all finite.
    pub fn new(x: &[f64], y: &[f64], period: f64) -> Result<Self> {
        let n = x.len();
        if n < 3 || y.len() != n {
            return Err(Error::invalid(
                "spline",
                "needs at least 3 knots with one value each",
            ));
        }
        positive("spline period", period)?;
        if x.iter().chain(y).any(|v| !v.is_finite()) {
            return Err(Error::invalid("spline", "knots must be finite"));
        }
        let h: Vec<f64> = (0..n)
            .map(|i| {
                if i + 1 < n {
                    x[i + 1] - x[i]
                } else {
                    x[0] + period - x[n - 1]
                }
            })
            .collect();
        if h.iter().any(|&hi| hi <= 0.0) {
            return Err(Error::invalid(
                "spline",
                "knots must increase strictly within one period",
            ));
        }
        let slope = |i: usize| (y[(i + 1) % n] - y[i]) / h[i];
        let prev = |i: usize| (i + n - 1) % n;
        // h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1} = 6 (slope_i - slope_{i-1}).
        let sub = DVector::from_fn(n, |i, _| h[prev(i)]);
        let diag = DVector::from_fn(n, |i, _| 2.0 * (h[prev(i)] + h[i]));
        let sup = DVector::from_fn(n, |i, _| h[i]);
        let rhs = DVector::from_fn(n, |i, _| 6.0 * (slope(i) - slope(prev(i))));
        let m = solve_cyclic_tridiagonal(&sub, &diag, &sup, &rhs)
            .ok_or_else(|| Error::invalid("spline", "the periodic spline system is singular"))?;
        Ok(PeriodicSpline {
            x: x.to_vec(),
            y: y.to_vec(),
            m: m.iter().copied().collect(),
            period,
        })
    }

    pub fn knots(&self) -> (&[f64], &[f64]) {
        (&self.x, &self.y)
    }

    pub fn period(&self) -> f64 {
        self.period
    }

    /// Second derivative at each knot.
    pub fn curvatures(&self) -> &[f64] {
        &self.m
    }

    /// Value and first three derivatives at `x` (any real: wrapped into the period). The third
    /// derivative is constant on each interval.
    pub fn eval(&self, x: f64) -> [f64; 4] {
        let n = self.x.len();
        let x0 = self.x[0];
        let mut u = (x - x0).rem_euclid(self.period);
        if u >= self.period {
            u = 0.0;
        }
        let xi = x0 + u;
        let i = self.x.partition_point(|&k| k <= xi).saturating_sub(1);
        let (x_next, j) = if i + 1 < n {
            (self.x[i + 1], i + 1)
        } else {
            (x0 + self.period, 0)
        };
        let h = x_next - self.x[i];
        let t = xi - self.x[i];
        let (yi, yj, mi, mj) = (self.y[i], self.y[j], self.m[i], self.m[j]);
        let b = (yj - yi) / h - h * (2.0 * mi + mj) / 6.0;
        let c3 = (mj - mi) / (6.0 * h);
        [
            yi + t * (b + t * (0.5 * mi + t * c3)),
            b + t * (mi + 3.0 * c3 * t),
            mi + 6.0 * c3 * t,
            6.0 * c3,
        ]
    }
}

/// One row of a reference file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Row {
    pub x: f64,
    pub angle: f64,
}

/// A reference file as read, before the seam and the spline.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    pub rows: Vec<Row>,
    /// The axis as resolved (never `Auto`).
    pub axis: Axis,
    /// Why that axis ("header 'percent_gait_cycle'", "span 100", "given").
    pub axis_reason: String,
}

/// Reads a CSV of (percent or time, angle in degrees): an optional header row, then at least 4
/// rows with a strictly increasing first column and finite numbers. Extra columns are ignored;
/// lines starting with '#' are comments.
pub fn parse_csv(text: &str, source: &str, axis: Axis) -> Result<Curve> {
    let err = |reason: String| Error::input(source, reason);
    let (header, rows) = crate::io::xy_csv::read(
        text,
        source,
        crate::io::xy_csv::Columns {
            x: "percent or time",
            y: "angle",
        },
    )?;
    let rows: Vec<Row> = rows
        .into_iter()
        .map(|(x, angle)| Row { x, angle })
        .collect();
    if rows.len() < 4 {
        return Err(err(format!(
            "has {} data rows; a periodic cubic spline needs at least 4",
            rows.len()
        )));
    }
    let span = rows[rows.len() - 1].x - rows[0].x;
    let (axis, axis_reason) = match axis {
        Axis::Percent | Axis::Time => (axis, "given".to_string()),
        Axis::Auto => match header.as_deref() {
            Some(h) if h.contains("time") || h.ends_with("_s") || h.contains("(s)") => {
                (Axis::Time, format!("header '{h}'"))
            }
            Some(h) if h.contains("percent") || h.contains('%') || h.contains("pct") => {
                (Axis::Percent, format!("header '{h}'"))
            }
            _ if span >= 50.0 => (Axis::Percent, format!("span {span} (>= 50: percent)")),
            _ => (Axis::Time, format!("span {span} (< 50: seconds)")),
        },
    };
    Ok(Curve {
        rows,
        axis,
        axis_reason,
    })
}

/// The gait curve as a function of time: periodic with the stride time.
#[derive(Debug, Clone, PartialEq)]
pub struct GaitReference {
    spline: PeriodicSpline,
    stride_time: f64,
    /// File name, or "embedded".
    pub source: String,
    pub axis: Axis,
    pub axis_reason: String,
    pub seam: Seam,
    /// Closing row minus first row (deg), where the file has a closing row.
    pub seam_mismatch: Option<f64>,
    /// The stride time the file's own time axis gives (time axis only).
    pub data_stride_time: Option<f64>,
}

/// Relative tolerance for "this row is the next cycle's first instant".
const CLOSE_TOL: f64 = 1e-9;

impl GaitReference {
    /// The shipped Fukuchi et al. curve with stride time `stride_time` (s).
    pub fn embedded(stride_time: f64, seam: Seam) -> Result<Self> {
        let curve = parse_csv(EMBEDDED_CSV, "embedded reference", Axis::Percent)?;
        GaitReference::from_curve(curve, "embedded", Some(stride_time), seam)
    }

    /// Reads a user file. With a percent axis the stride time is `stride_time` (default
    /// [`DEFAULT_STRIDE_TIME`]); with a time axis it is the file's span, rescaled to
    /// `stride_time` when that is given.
    pub fn load(path: &Path, axis: Axis, stride_time: Option<f64>, seam: Seam) -> Result<Self> {
        let name = path.display().to_string();
        let text = crate::io::table::read_text(path)?;
        let curve = parse_csv(&text, &name, axis)?;
        GaitReference::from_curve(curve, &name, stride_time, seam)
    }

    pub fn from_curve(
        curve: Curve,
        source: &str,
        stride_time: Option<f64>,
        seam: Seam,
    ) -> Result<Self> {
        if let Some(t) = stride_time {
            positive("stride time", t)?;
        }
        let rows = &curve.rows;
        let n = rows.len();
        let x0 = rows[0].x;
        let last = rows[n - 1];
        let (period, closes, data_stride_time) = match curve.axis {
            Axis::Time => {
                let p = last.x - x0;
                (p, true, Some(p))
            }
            _ => {
                let p = 100.0;
                let end = x0 + p;
                if last.x > end + CLOSE_TOL * p {
                    return Err(Error::input(
                        source,
                        format!(
                            "percent runs from {x0} to {}, more than one gait cycle (100 %)",
                            last.x
                        ),
                    ));
                }
                (p, (last.x - end).abs() <= CLOSE_TOL * p, None)
            }
        };
        let stride_time = stride_time
            .or(data_stride_time)
            .unwrap_or(DEFAULT_STRIDE_TIME);
        let kept = if closes { &rows[..n - 1] } else { &rows[..] };
        let xs: Vec<f64> = kept.iter().map(|r| r.x).collect();
        let mut ys: Vec<f64> = kept.iter().map(|r| r.angle).collect();
        let seam_mismatch = closes.then(|| last.angle - rows[0].angle);
        if closes && seam == Seam::Average {
            ys[0] = 0.5 * (rows[0].angle + last.angle);
        }
        let spline = PeriodicSpline::new(&xs, &ys, period)
            .map_err(|e| Error::input(source, e.to_string()))?;
        Ok(GaitReference {
            spline,
            stride_time,
            source: source.to_string(),
            axis: curve.axis,
            axis_reason: curve.axis_reason,
            seam,
            seam_mismatch,
            data_stride_time,
        })
    }

    pub fn stride_time(&self) -> f64 {
        self.stride_time
    }

    pub fn spline(&self) -> &PeriodicSpline {
        &self.spline
    }

    /// Angle (deg) and its first three time derivatives at time `t` (s); t = 0 is the first
    /// row (heel strike for the embedded curve).
    pub fn at(&self, t: f64) -> [f64; 4] {
        let p = self.spline.period();
        let scale = p / self.stride_time;
        let x = self.spline.knots().0[0] + t * scale;
        let d = self.spline.eval(x);
        [
            d[0],
            d[1] * scale,
            d[2] * scale * scale,
            d[3] * scale * scale * scale,
        ]
    }

    /// Phase of time `t` in percent of the stride, 0 <= phase < 100.
    pub fn phase_percent(&self, t: f64) -> f64 {
        phase_percent(t, self.stride_time)
    }
}

/// Phase of `t` in a cycle of length `period`, in percent (0 <= phase < 100).
pub fn phase_percent(t: f64, period: f64) -> f64 {
    let f = (t / period).rem_euclid(1.0);
    // Samples that land on a stride boundary up to rounding belong to the new stride.
    if f > 1.0 - 1e-9 { 0.0 } else { 100.0 * f }
}
