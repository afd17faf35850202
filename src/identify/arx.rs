//! ARX models as MATLAB's `arx` defines them (the paper's eq. 2/3):
//!
//! ```text
//! A(q) y = B(q) u(k - nk) + e:
//! y[k] + a1 y[k-1] + ... + a_na y[k-na] = b1 u[k-nk] + ... + b_nb u[k-nk-nb+1] + e[k]
//! ```
//!
//! with no intercept, so the rest levels must be removed first (`--offset initial` or `mean`).
//! A model of orders [na nb nk] is the least-squares solution over the samples whose regressors
//! are all measured, k >= max(na, nk + nb - 1), as MATLAB's time-domain `arx` computes it. The
//! delay nk is chosen as `delayest` does (ARX[2 2 nk] for every nk in range, the smallest loss),
//! then na and nb by AIC over their ranges at that delay (`arxstruc`/`selstruc` with 'aic'), each
//! comparison on rows common to all its candidates.

use std::ops::RangeInclusive;
use std::str::FromStr;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};

/// Orders [na nb nk].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub struct ArxOrders {
    pub na: usize,
    pub nb: usize,
    pub nk: usize,
}

impl ArxOrders {
    /// First sample whose regressors are all inside the record.
    pub fn first_row(self) -> usize {
        self.na.max(self.nk + self.nb - 1)
    }

    pub fn n_params(self) -> usize {
        self.na + self.nb
    }
}

/// A fitted ARX model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Arx {
    pub orders: ArxOrders,
    /// a1..a_na (A(q) = 1 + a1 q^-1 + ...).
    pub a: Vec<f64>,
    /// b1..b_nb (B(q) q^-nk = b1 q^-nk + ...).
    pub b: Vec<f64>,
    pub ts: f64,
}

impl Arx {
    pub fn n_params(&self) -> usize {
        self.orders.n_params()
    }

    /// Output level at rest for the constant input `u`, B(1) / A(1) u, or None for a pole at z = 1.
    pub fn rest(&self, u: f64) -> Option<f64> {
        let a1 = 1.0 + self.a.iter().sum::<f64>();
        (a1.abs() > 1e-12).then(|| self.b.iter().sum::<f64>() * u / a1)
    }

    /// Simulation (output-error) response to `u`, the past held at rest at `u_init`.
    pub fn simulate(&self, u: &[f64], u_init: f64) -> Vec<f64> {
        let y0 = self.rest(u_init).unwrap_or(0.0);
        let at = |v: &[f64], j: isize, rest: f64| if j < 0 { rest } else { v[j as usize] };
        let mut y: Vec<f64> = Vec::with_capacity(u.len());
        for k in 0..u.len() as isize {
            let mut acc = 0.0;
            for (i, ai) in self.a.iter().enumerate() {
                acc -= ai * at(&y, k - 1 - i as isize, y0);
            }
            for (i, bi) in self.b.iter().enumerate() {
                acc += bi * at(u, k - self.orders.nk as isize - i as isize, u_init);
            }
            y.push(acc);
        }
        y
    }

    /// One-step-ahead predictions from measured outputs, for rows k >= first_row.
    pub fn predict(&self, u: &[f64], y: &[f64]) -> Vec<f64> {
        (self.orders.first_row()..y.len())
            .map(|k| {
                let mut acc = 0.0;
                for (i, ai) in self.a.iter().enumerate() {
                    acc -= ai * y[k - 1 - i];
                }
                for (i, bi) in self.b.iter().enumerate() {
                    acc += bi * u[k - self.orders.nk - i];
                }
                acc
            })
            .collect()
    }

    /// The prediction errors `e[k] = A(q) y[k] - B(q) u[k - nk]`, k >= first_row: the residuals of
    /// an ARX model, whose noise model is 1/A (what MATLAB's `resid` tests).
    pub fn residuals(&self, u: &[f64], y: &[f64]) -> Vec<f64> {
        let first = self.orders.first_row();
        y[first.min(y.len())..]
            .iter()
            .zip(self.predict(u, y))
            .map(|(a, b)| a - b)
            .collect()
    }
}

/// One regressor column: -y[k - lag] or u[k - lag].
#[derive(Debug, Clone, Copy, PartialEq)]
enum Reg {
    Y(usize),
    U(usize),
}

/// Phi^T Phi, Phi^T y and y^T y over rows `first..`, for the columns `regs`.
fn gram(u: &[f64], y: &[f64], regs: &[Reg], first: usize) -> (DMatrix<f64>, DVector<f64>, f64) {
    let p = regs.len();
    let mut g = vec![0.0; p * p];
    let mut r = vec![0.0; p];
    let mut yty = 0.0;
    let mut row = vec![0.0; p];
    for k in first..y.len() {
        for (v, reg) in row.iter_mut().zip(regs) {
            *v = match *reg {
                Reg::Y(l) => -y[k - l],
                Reg::U(l) => u[k - l],
            };
        }
        let yk = y[k];
        yty += yk * yk;
        for i in 0..p {
            r[i] += row[i] * yk;
            for j in i..p {
                g[i * p + j] += row[i] * row[j];
            }
        }
    }
    let g = DMatrix::from_fn(p, p, |i, j| g[i.min(j) * p + i.max(j)]);
    (g, DVector::from_vec(r), yty)
}

/// The mean squared prediction error of the least-squares solution on the sub-system `idx` of a
/// Gram matrix, over `rows` rows: (y^T y - theta^T r) / rows.
fn gram_loss(g: &DMatrix<f64>, r: &DVector<f64>, yty: f64, idx: &[usize], rows: usize) -> f64 {
    let gs = DMatrix::from_fn(idx.len(), idx.len(), |i, j| g[(idx[i], idx[j])]);
    let rs = DVector::from_fn(idx.len(), |i, _| r[idx[i]]);
    let svd = gs.svd(true, true);
    let smax = svd.singular_values.max();
    let theta = match svd.solve(&rs, smax * 1e-13) {
        Ok(t) => t,
        Err(_) => return f64::INFINITY,
    };
    ((yty - theta.dot(&rs)) / rows as f64).max(0.0)
}

/// Least-squares ARX of fixed orders over the rows k >= max(na, nk + nb - 1), as MATLAB's `arx`:
/// the regression matrix is solved by SVD (not through the normal equations, which square its
/// condition number).
pub fn fit(u: &[f64], y: &[f64], orders: ArxOrders, ts: f64) -> Result<Arx> {
    let ArxOrders { na, nb, nk } = orders;
    if nb == 0 {
        return Err(Error::invalid("ARX orders", "nb must be >= 1"));
    }
    let first = orders.first_row();
    let p = na + nb;
    if y.len() < first + p {
        return Err(Error::invalid(
            "ARX orders",
            format!(
                "[{na} {nb} {nk}] needs at least {} samples, the record has {}",
                first + p,
                y.len()
            ),
        ));
    }
    let rows = y.len() - first;
    let phi = DMatrix::from_fn(rows, p, |r, c| {
        let k = r + first;
        if c < na {
            -y[k - 1 - c]
        } else {
            u[k - nk - (c - na)]
        }
    });
    let rhs = DVector::from_iterator(rows, y[first..].iter().copied());
    let svd = phi.svd(true, true);
    let smax = svd.singular_values.max();
    let theta = svd
        .solve(&rhs, smax * 1e-12)
        .map_err(|e| Error::invalid("ARX", e.to_string()))?;
    Ok(Arx {
        orders,
        a: theta.rows(0, na).iter().copied().collect(),
        b: theta.rows(na, nb).iter().copied().collect(),
        ts,
    })
}

/// Ranges of orders for the search.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ArxSearch {
    pub na: RangeInclusive<usize>,
    pub nb: RangeInclusive<usize>,
    /// The delays `delayest` compares (MATLAB's default 0..20).
    pub nk: RangeInclusive<usize>,
}

impl Default for ArxSearch {
    fn default() -> Self {
        ArxSearch {
            na: 1..=4,
            nb: 1..=4,
            nk: 0..=20,
        }
    }
}

impl FromStr for ArxSearch {
    type Err = Error;
    /// "NA,NB,NK", each a number or a range "LO:HI", e.g. "2,2,1" or "1:4,1:4,0:20".
    fn from_str(s: &str) -> Result<Self> {
        let bad = |why: String| {
            Error::invalid(
                "--arx",
                format!("'{s}': {why}; expected NA,NB,NK with each a number or LO:HI"),
            )
        };
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        if parts.len() != 3 {
            return Err(bad(format!("{} field(s)", parts.len())));
        }
        let range = |p: &str| -> Result<RangeInclusive<usize>> {
            let (lo, hi) = match p.split_once(':') {
                Some((a, b)) => (a.trim(), b.trim()),
                None => (p, p),
            };
            let lo: usize = lo
                .parse()
                .map_err(|_| bad(format!("'{p}' is not a count")))?;
            let hi: usize = hi
                .parse()
                .map_err(|_| bad(format!("'{p}' is not a count")))?;
            if lo > hi {
                return Err(bad(format!("{lo}:{hi} is empty")));
            }
            Ok(lo..=hi)
        };
        let search = ArxSearch {
            na: range(parts[0])?,
            nb: range(parts[1])?,
            nk: range(parts[2])?,
        };
        if *search.nb.start() == 0 {
            return Err(bad("nb must be >= 1".into()));
        }
        if *search.na.end() > 20 || *search.nb.end() > 20 || *search.nk.end() > 1000 {
            return Err(bad(
                "orders above 20 (na, nb) or 1000 (nk) are not supported".into(),
            ));
        }
        Ok(search)
    }
}

/// One order tried by the search.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ArxCandidate {
    pub orders: ArxOrders,
    /// Mean squared one-step prediction error on the common rows.
    pub loss: f64,
    pub aic: f64,
}

/// What the search did: the delay comparison, the orders tried, the model, and notes (an order
/// on the edge of its range).
#[derive(Debug, Clone, Serialize)]
pub struct ArxResult {
    pub model: Arx,
    /// (nk, loss of ARX[2 2 nk]) as `delayest` compares them; empty for a single nk.
    pub delays: Vec<(usize, f64)>,
    pub tried: Vec<ArxCandidate>,
    pub notes: Vec<String>,
}

/// The first row `delayest` compares its ARX[2 2 nk] on.
fn delay_first(search: &ArxSearch) -> usize {
    2.max(search.nk.end() + 1)
}

/// The first row the orders at delay `nk` are compared on.
fn order_first(search: &ArxSearch, nk: usize) -> usize {
    (*search.na.end()).max(nk + search.nb.end() - 1)
}

/// Whether a record of `len` samples supports the search: at least twice as many rows as the
/// largest model's parameters, for the delay comparison and for the orders at the largest delay.
pub fn supported(len: usize, search: &ArxSearch) -> bool {
    let p = search.na.end() + search.nb.end();
    let delays = search.nk.start() == search.nk.end() || len >= delay_first(search) + 8;
    delays && len >= order_first(search, *search.nk.end()) + 2 * p
}

/// MATLAB's `delayest`: the nk in `range` whose ARX[2 2 nk] has the smallest loss on the rows
/// from `first`. Losses equal to rounding (a record without noise, where ARX[2 2 nk-1] with
/// b1 = 0 fits as well) go to the larger delay.
fn delayest(
    u: &[f64],
    y: &[f64],
    range: RangeInclusive<usize>,
    first: usize,
) -> (usize, Vec<(usize, f64)>) {
    let rows = y.len() - first;
    let losses: Vec<(usize, f64)> = range
        .collect::<Vec<_>>()
        .par_iter()
        .map(|&nk| {
            let regs = [Reg::Y(1), Reg::Y(2), Reg::U(nk), Reg::U(nk + 1)];
            let (g, r, yty) = gram(u, y, &regs, first);
            (nk, gram_loss(&g, &r, yty, &[0, 1, 2, 3], rows))
        })
        .collect();
    let min = losses.iter().map(|l| l.1).fold(f64::INFINITY, f64::min);
    let msq = y[first..].iter().map(|v| v * v).sum::<f64>() / rows as f64;
    let nk = losses
        .iter()
        .filter(|l| l.1 <= min + 1e-10 * msq)
        .map(|l| l.0)
        .max()
        .unwrap_or(0);
    (nk, losses)
}

/// Chooses the delay as `delayest` does (on the rows every ARX[2 2 nk] of the range can use),
/// then na and nb by AIC (N ln V + 2 np) on the rows every order at that delay can use, and fits
/// the chosen orders on their own rows.
pub fn search(u: &[f64], y: &[f64], search: &ArxSearch, ts: f64) -> Result<ArxResult> {
    if !supported(y.len(), search) {
        return Err(Error::invalid(
            "--arx",
            format!(
                "the record's {} samples are too few for the ARX orders na {:?}, nb {:?}, nk {:?}",
                y.len(),
                search.na,
                search.nb,
                search.nk
            ),
        ));
    }
    let (nk, delays) = if search.nk.start() == search.nk.end() {
        (*search.nk.start(), Vec::new())
    } else {
        delayest(u, y, search.nk.clone(), delay_first(search))
    };
    let first = order_first(search, nk);
    let rows = y.len() - first;
    let na_max = *search.na.end();
    let nb_max = *search.nb.end();
    let regs: Vec<Reg> = (1..=na_max)
        .map(Reg::Y)
        .chain((0..nb_max).map(|i| Reg::U(nk + i)))
        .collect();
    let (g, r, yty) = gram(u, y, &regs, first);
    let mut tried = Vec::new();
    for na in search.na.clone() {
        for nb in search.nb.clone() {
            let idx: Vec<usize> = (0..na).chain(na_max..na_max + nb).collect();
            let loss = gram_loss(&g, &r, yty, &idx, rows);
            let np = na + nb;
            tried.push(ArxCandidate {
                orders: ArxOrders { na, nb, nk },
                loss,
                aic: rows as f64 * loss.max(f64::MIN_POSITIVE).ln() + 2.0 * np as f64,
            });
        }
    }
    let best = (0..tried.len())
        .min_by(|&a, &b| tried[a].aic.total_cmp(&tried[b].aic))
        .ok_or_else(|| Error::invalid("--arx", "no order to try"))?;
    let orders = tried[best].orders;
    let model = fit(u, y, orders, ts)?;
    let mut notes = Vec::new();
    let mut edge = |what: &str, v: usize, r: &RangeInclusive<usize>, low_too: bool| {
        if r.start() == r.end() {
            return;
        }
        if v == *r.end() {
            notes.push(format!(
                "ARX {what} = {v} is the top of the searched range {}:{} (widen it with --arx)",
                r.start(),
                r.end()
            ));
        } else if low_too && v == *r.start() && *r.start() > 0 {
            notes.push(format!(
                "ARX {what} = {v} is the bottom of the searched range {}:{} (widen it with --arx)",
                r.start(),
                r.end()
            ));
        }
    };
    edge("na", orders.na, &search.na, false);
    edge("nb", orders.nb, &search.nb, false);
    edge("nk", orders.nk, &search.nk, true);
    Ok(ArxResult {
        model,
        delays,
        tried,
        notes,
    })
}
