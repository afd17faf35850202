//! ARX models A(q) y = B(q) u + e (the paper's eq. 2/3, MATLAB's `arx`):
//!
//! y[k] + a1 y[k-1] + ... + a_na y[k-na] = b1 u[k-nk] + ... + b_nb u[k-nk-nb+1] (+ c) + e[k]
//!
//! estimated by linear least squares (nalgebra SVD), with the orders chosen over a range by AIC
//! on the one-step prediction error (MATLAB's `arxstruc`/`selstruc` with 'aic'), all orders
//! compared on the same rows.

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
    fn first_row(self) -> usize {
        self.na.max(self.nk + self.nb - 1)
    }
}

/// A fitted ARX model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Arx {
    pub orders: ArxOrders,
    /// a1..a_na.
    pub a: Vec<f64>,
    /// b1..b_nb.
    pub b: Vec<f64>,
    /// Equation constant c (estimated when the data keep an output level), else 0.
    pub c: f64,
    pub ts: f64,
}

impl Arx {
    pub fn n_params(&self, with_constant: bool) -> usize {
        self.orders.na + self.orders.nb + usize::from(with_constant)
    }

    /// Output level at rest for the constant input `u`, or None for a pole at z = 1.
    pub fn rest(&self, u: f64) -> Option<f64> {
        let a1 = 1.0 + self.a.iter().sum::<f64>();
        (a1.abs() > 1e-12).then(|| (self.b.iter().sum::<f64>() * u + self.c) / a1)
    }

    /// Simulation (output-error) response to `u`, the past held at rest at `u_init`.
    pub fn simulate(&self, u: &[f64], u_init: f64) -> Vec<f64> {
        let y0 = self.rest(u_init).unwrap_or(0.0);
        let at = |v: &[f64], j: isize, rest: f64| if j < 0 { rest } else { v[j as usize] };
        let mut y: Vec<f64> = Vec::with_capacity(u.len());
        for k in 0..u.len() as isize {
            let mut acc = self.c;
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
                let mut acc = self.c;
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
}

/// Estimates the ARX model of `orders` from rows `first..` (at least the orders' first row).
fn estimate(
    u: &[f64],
    y: &[f64],
    orders: ArxOrders,
    constant: bool,
    first: usize,
    ts: f64,
) -> Result<(Arx, f64)> {
    let ArxOrders { na, nb, nk } = orders;
    if nb == 0 {
        return Err(Error::invalid("ARX orders", "nb must be >= 1"));
    }
    let first = first.max(orders.first_row());
    let p = na + nb + usize::from(constant);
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
        } else if c < na + nb {
            u[k - nk - (c - na)]
        } else {
            1.0
        }
    });
    let rhs = DVector::from_iterator(rows, y[first..].iter().copied());
    let svd = phi.clone().svd(true, true);
    let smax = svd.singular_values.max();
    let theta = svd
        .solve(&rhs, smax * 1e-12)
        .map_err(|e| Error::invalid("ARX", e.to_string()))?;
    let loss = (rhs - &phi * &theta).norm_squared() / rows as f64;
    let arx = Arx {
        orders,
        a: theta.rows(0, na).iter().copied().collect(),
        b: theta.rows(na, nb).iter().copied().collect(),
        c: if constant { theta[na + nb] } else { 0.0 },
        ts,
    };
    Ok((arx, loss))
}

/// Least-squares ARX of fixed orders on all usable rows. `constant` adds the equation constant c.
pub fn fit(u: &[f64], y: &[f64], orders: ArxOrders, constant: bool, ts: f64) -> Result<Arx> {
    estimate(u, y, orders, constant, 0, ts).map(|r| r.0)
}

/// Ranges of orders for the search.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ArxSearch {
    pub na: RangeInclusive<usize>,
    pub nb: RangeInclusive<usize>,
    pub nk: RangeInclusive<usize>,
}

impl Default for ArxSearch {
    fn default() -> Self {
        ArxSearch {
            na: 1..=4,
            nb: 1..=4,
            nk: 0..=10,
        }
    }
}

impl FromStr for ArxSearch {
    type Err = Error;
    /// "NA,NB,NK", each a number or a range "LO:HI", e.g. "2,2,1" or "1:4,1:4,0:10".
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

/// The orders in `search` that a record of `len` samples supports with at least twice as many
/// rows as parameters, all counted from the same first row.
pub fn supported_orders(len: usize, search: &ArxSearch, constant: bool) -> Vec<ArxOrders> {
    let all: Vec<ArxOrders> = search
        .na
        .clone()
        .flat_map(|na| {
            search
                .nb
                .clone()
                .flat_map(move |nb| search.nk.clone().map(move |nk| ArxOrders { na, nb, nk }))
        })
        .collect();
    let n_par = |o: &ArxOrders| o.na + o.nb + usize::from(constant);
    let supported = |o: &ArxOrders, first: usize| len >= first + 2 * n_par(o);
    let all: Vec<ArxOrders> = all
        .into_iter()
        .filter(|o| supported(o, o.first_row()))
        .collect();
    let first = all.iter().map(|o| o.first_row()).max().unwrap_or(0);
    all.into_iter().filter(|o| supported(o, first)).collect()
}

/// Tries every order in `search` that the record can support (at least twice as many rows as
/// parameters) on the same rows and returns the model with the lowest AIC (N ln V + 2 np) and
/// every candidate tried.
pub fn search(
    u: &[f64],
    y: &[f64],
    search: &ArxSearch,
    constant: bool,
    ts: f64,
) -> Result<(Arx, Vec<ArxCandidate>)> {
    let all = supported_orders(y.len(), search, constant);
    let first = all.iter().map(|o| o.first_row()).max().unwrap_or(0);
    if all.is_empty() {
        return Err(Error::invalid(
            "--arx",
            format!(
                "the record's {} samples are too few for any ARX order in na {:?}, nb {:?}, nk {:?}",
                y.len(),
                search.na,
                search.nb,
                search.nk
            ),
        ));
    }
    let fits: Vec<(Arx, f64)> = all
        .par_iter()
        .map(|&o| estimate(u, y, o, constant, first, ts))
        .collect::<Result<_>>()?;
    let rows = (y.len() - first) as f64;
    let tried: Vec<ArxCandidate> = fits
        .iter()
        .map(|(m, loss)| ArxCandidate {
            orders: m.orders,
            loss: *loss,
            aic: rows * loss.max(f64::MIN_POSITIVE).ln() + 2.0 * m.n_params(constant) as f64,
        })
        .collect();
    let best = (0..tried.len())
        .min_by(|&a, &b| tried[a].aic.total_cmp(&tried[b].aic))
        .ok_or_else(|| Error::invalid("--arx", "no order to try"))?;
    Ok((fits[best].0.clone(), tried))
}
