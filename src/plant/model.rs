//! Continuous plant models: transfer functions with an input delay, and the process models of
//! MATLAB's System Identification Toolbox (`idproc` names: Kp, Tp1, Tp2, Tp3, Tw, Zeta, Tz, Td).

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, finite, non_negative, positive};

/// Highest plant order the kernels (CPU f32 and WGSL) step. The f64 path shares the limit so that
/// every plant runs on every path.
pub const MAX_ORDER: usize = 4;

/// A plant as a user writes it (TOML/JSON `--plant` file, `[plant]` table, `identify --out`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", deny_unknown_fields)]
pub enum Plant {
    /// Kp e^{-Td s} / (Tp1 s + 1)
    P1D {
        #[serde(rename = "Kp")]
        kp: f64,
        #[serde(rename = "Tp1")]
        tp1: f64,
        #[serde(rename = "Td", default)]
        td: f64,
    },
    /// Kp (1 + Tz s) e^{-Td s} / (Tp1 s + 1)
    P1DZ {
        #[serde(rename = "Kp")]
        kp: f64,
        #[serde(rename = "Tp1")]
        tp1: f64,
        #[serde(rename = "Tz")]
        tz: f64,
        #[serde(rename = "Td", default)]
        td: f64,
    },
    /// Kp e^{-Td s} / ((Tp1 s + 1)(Tp2 s + 1))
    P2D {
        #[serde(rename = "Kp")]
        kp: f64,
        #[serde(rename = "Tp1")]
        tp1: f64,
        #[serde(rename = "Tp2")]
        tp2: f64,
        #[serde(rename = "Td", default)]
        td: f64,
    },
    /// Kp (1 + Tz s) e^{-Td s} / ((Tp1 s + 1)(Tp2 s + 1))
    P2DZ {
        #[serde(rename = "Kp")]
        kp: f64,
        #[serde(rename = "Tp1")]
        tp1: f64,
        #[serde(rename = "Tp2")]
        tp2: f64,
        #[serde(rename = "Tz")]
        tz: f64,
        #[serde(rename = "Td", default)]
        td: f64,
    },
    /// Underdamped pair: Kp e^{-Td s} / (Tw^2 s^2 + 2 Zeta Tw s + 1)
    P2DU {
        #[serde(rename = "Kp")]
        kp: f64,
        #[serde(rename = "Tw")]
        tw: f64,
        #[serde(rename = "Zeta")]
        zeta: f64,
        #[serde(rename = "Td", default)]
        td: f64,
    },
    /// Kp e^{-Td s} / ((Tp1 s + 1)(Tp2 s + 1)(Tp3 s + 1))
    P3D {
        #[serde(rename = "Kp")]
        kp: f64,
        #[serde(rename = "Tp1")]
        tp1: f64,
        #[serde(rename = "Tp2")]
        tp2: f64,
        #[serde(rename = "Tp3")]
        tp3: f64,
        #[serde(rename = "Td", default)]
        td: f64,
    },
    /// num(s) / den(s) e^{-delay s}, coefficients in descending powers of s.
    #[serde(rename = "tf")]
    Tf {
        num: Vec<f64>,
        den: Vec<f64>,
        #[serde(default)]
        delay: f64,
    },
}

impl Default for Plant {
    fn default() -> Self {
        Plant::paper()
    }
}

/// A proper transfer function with input delay, denominator normalised to be monic:
/// G(s) = direct + num(s) / den(s) with num/den strictly proper.
#[derive(Debug, Clone, PartialEq)]
pub struct TransferFunction {
    /// Descending powers of the strictly proper part, length n (degree n-1 at most, zero-padded).
    pub num: Vec<f64>,
    /// Descending powers without the leading 1: s^n + den[0] s^{n-1} + ... + den[n-1].
    pub den: Vec<f64>,
    /// The direct feedthrough G(infinity): nonzero for a biproper plant (P1DZ, say).
    pub direct: f64,
    pub delay: f64,
}

/// Continuous state space x' = A x + B u(t - delay), y = C x + feedthrough u(t - delay).
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpace {
    pub a: DMatrix<f64>,
    pub b: DVector<f64>,
    pub c: DVector<f64>,
    /// D, nonzero only for a biproper plant; docs/model.md section 2 says how it is sampled.
    pub feedthrough: f64,
    pub delay: f64,
}

impl Plant {
    /// The paper's identified knee model, eq. (4): 21.635 e^{-0.15 s} / (7.733 s^2 + 7.23 s + 1),
    /// torque in N m to knee angle in degrees.
    pub fn paper() -> Self {
        Plant::Tf {
            num: vec![21.635],
            den: vec![7.733, 7.23, 1.0],
            delay: 0.15,
        }
    }

    /// MATLAB's name for the structure ("P2D", ..., "tf").
    pub fn kind(&self) -> &'static str {
        match self {
            Plant::P1D { .. } => "P1D",
            Plant::P1DZ { .. } => "P1DZ",
            Plant::P2D { .. } => "P2D",
            Plant::P2DZ { .. } => "P2DZ",
            Plant::P2DU { .. } => "P2DU",
            Plant::P3D { .. } => "P3D",
            Plant::Tf { .. } => "tf",
        }
    }

    pub fn delay(&self) -> f64 {
        match *self {
            Plant::P1D { td, .. }
            | Plant::P1DZ { td, .. }
            | Plant::P2D { td, .. }
            | Plant::P2DZ { td, .. }
            | Plant::P2DU { td, .. }
            | Plant::P3D { td, .. } => td,
            Plant::Tf { delay, .. } => delay,
        }
    }

    /// The same plant with another delay.
    pub fn with_delay(&self, delay: f64) -> Plant {
        let mut p = self.clone();
        match &mut p {
            Plant::P1D { td, .. }
            | Plant::P1DZ { td, .. }
            | Plant::P2D { td, .. }
            | Plant::P2DZ { td, .. }
            | Plant::P2DU { td, .. }
            | Plant::P3D { td, .. } => *td = delay,
            Plant::Tf { delay: d, .. } => *d = delay,
        }
        p
    }

    /// Checks every parameter and returns the plant as a monic, proper transfer function.
    pub fn transfer_function(&self) -> Result<TransferFunction> {
        let delay = non_negative("plant delay", finite("plant delay", self.delay())?)?;
        let (num, den): (Vec<f64>, Vec<f64>) = match *self {
            Plant::P1D { kp, tp1, .. } => (vec![gain(kp)?], vec![pos("Tp1", tp1)?, 1.0]),
            Plant::P1DZ { kp, tp1, tz, .. } => (
                vec![gain(kp)? * finite("Tz", tz)?, kp],
                vec![pos("Tp1", tp1)?, 1.0],
            ),
            Plant::P2D { kp, tp1, tp2, .. } => {
                (vec![gain(kp)?], poly2(pos("Tp1", tp1)?, pos("Tp2", tp2)?))
            }
            Plant::P2DZ {
                kp, tp1, tp2, tz, ..
            } => (
                vec![gain(kp)? * finite("Tz", tz)?, kp],
                poly2(pos("Tp1", tp1)?, pos("Tp2", tp2)?),
            ),
            Plant::P2DU { kp, tw, zeta, .. } => {
                let tw = pos("Tw", tw)?;
                let zeta = pos("Zeta", zeta)?;
                (vec![gain(kp)?], vec![tw * tw, 2.0 * zeta * tw, 1.0])
            }
            Plant::P3D {
                kp, tp1, tp2, tp3, ..
            } => {
                let d2 = poly2(pos("Tp1", tp1)?, pos("Tp2", tp2)?);
                let t3 = pos("Tp3", tp3)?;
                (
                    vec![gain(kp)?],
                    vec![d2[0] * t3, d2[0] + d2[1] * t3, d2[1] + t3, 1.0],
                )
            }
            Plant::Tf {
                ref num, ref den, ..
            } => {
                for (i, &c) in num.iter().chain(den.iter()).enumerate() {
                    finite(&format!("tf coefficient {i}"), c)?;
                }
                (num.clone(), den.clone())
            }
        };
        TransferFunction::new(&num, &den, delay)
    }

    /// The realisation every simulator and the identification fit step. A transfer function is
    /// realised in controllable canonical form; a process model as the cascade it is written as
    /// (see [`process_realisation`]), which stays well conditioned over wide time-constant ranges.
    pub fn state_space(&self) -> Result<StateSpace> {
        let tf = self.transfer_function()?;
        let (lags, kp, tz) = match *self {
            Plant::Tf { .. } => return Ok(tf.state_space()),
            Plant::P1D { kp, tp1, .. } => (Lags::Real(vec![tp1]), kp, 0.0),
            Plant::P1DZ { kp, tp1, tz, .. } => (Lags::Real(vec![tp1]), kp, tz),
            Plant::P2D { kp, tp1, tp2, .. } => (Lags::Real(vec![tp1, tp2]), kp, 0.0),
            Plant::P2DZ {
                kp, tp1, tp2, tz, ..
            } => (Lags::Real(vec![tp1, tp2]), kp, tz),
            Plant::P3D {
                kp, tp1, tp2, tp3, ..
            } => (Lags::Real(vec![tp1, tp2, tp3]), kp, 0.0),
            Plant::P2DU { kp, tw, zeta, .. } => (Lags::Underdamped { tw, zeta }, kp, 0.0),
        };
        Ok(process_realisation(&lags, kp, tz, tf.delay))
    }
}

/// The lags of a process model: time constants of a cascade of first-order lags, or the
/// underdamped pair Tw^2 s^2 + 2 Zeta Tw s + 1.
#[derive(Debug, Clone, PartialEq)]
pub enum Lags {
    Real(Vec<f64>),
    Underdamped { tw: f64, zeta: f64 },
}

impl Lags {
    pub fn order(&self) -> usize {
        match self {
            Lags::Real(t) => t.len(),
            Lags::Underdamped { .. } => 2,
        }
    }
}

/// Kp (1 + Tz s) e^{-delay s} / lags(s), realised with unit-DC-gain states whose last is the
/// lag cascade's output: x_1' = (u - x_1) / T_1, x_i' = (x_{i-1} - x_i) / T_i for real lags;
/// x_1 = Tw y0', x_2 = y0 for the underdamped pair. The zero adds Tz times the output's rate,
/// Tz C0 (A x + B u): a row on the state and, for order 1, a direct feedthrough.
/// The parameters are not checked here ([`Plant::transfer_function`] does).
pub fn process_realisation(lags: &Lags, kp: f64, tz: f64, delay: f64) -> StateSpace {
    let n = lags.order();
    let mut a = DMatrix::zeros(n, n);
    let mut b = DVector::zeros(n);
    match lags {
        Lags::Underdamped { tw, zeta } => {
            // Tw^2 y'' + 2 zeta Tw y' + y = u with x1 = Tw y', x2 = y.
            a[(0, 0)] = -2.0 * zeta / tw;
            a[(0, 1)] = -1.0 / tw;
            a[(1, 0)] = 1.0 / tw;
            b[0] = 1.0 / tw;
        }
        Lags::Real(t) => {
            for i in 0..n {
                a[(i, i)] = -1.0 / t[i];
                if i > 0 {
                    a[(i, i - 1)] = 1.0 / t[i];
                }
            }
            b[0] = 1.0 / t[0];
        }
    }
    let mut c0 = DVector::zeros(n);
    c0[n - 1] = 1.0;
    let rate_row = a.row(n - 1).transpose();
    let c = (&c0 + rate_row * tz) * kp;
    let feedthrough = kp * tz * b[n - 1];
    StateSpace {
        a,
        b,
        c,
        feedthrough,
        delay,
    }
}

fn gain(k: f64) -> Result<f64> {
    finite("Kp", k)?;
    if k == 0.0 {
        return Err(Error::invalid("Kp", "a plant gain of 0 has no response"));
    }
    Ok(k)
}

fn pos(name: &str, t: f64) -> Result<f64> {
    positive(name, t)
}

/// (t1 s + 1)(t2 s + 1) in descending powers.
fn poly2(t1: f64, t2: f64) -> Vec<f64> {
    vec![t1 * t2, t1 + t2, 1.0]
}

impl TransferFunction {
    /// Normalises `num/den` (descending powers) to a monic denominator. Fails unless the result is
    /// proper and of order 1..=4; a biproper one (numerator degree = denominator degree) is
    /// realised with one more state (docs/model.md section 2), so it may have order 3 at most.
    pub fn new(num: &[f64], den: &[f64], delay: f64) -> Result<Self> {
        let den: Vec<f64> = den.iter().copied().skip_while(|&c| c == 0.0).collect();
        let num: Vec<f64> = num.iter().copied().skip_while(|&c| c == 0.0).collect();
        if den.len() < 2 {
            return Err(Error::invalid(
                "transfer function",
                "the denominator must have degree >= 1",
            ));
        }
        if num.is_empty() {
            return Err(Error::invalid("transfer function", "the numerator is zero"));
        }
        let n = den.len() - 1;
        if n > MAX_ORDER {
            return Err(Error::invalid(
                "transfer function",
                format!("order {n} is above the supported {MAX_ORDER}"),
            ));
        }
        if num.len() > n + 1 {
            return Err(Error::invalid(
                "transfer function",
                "must be proper (numerator degree at most the denominator degree)",
            ));
        }
        if num.len() == n + 1 && n + 1 > MAX_ORDER {
            return Err(Error::invalid(
                "transfer function",
                format!(
                    "a biproper transfer function of order {n} needs {} states; at most {MAX_ORDER} are supported",
                    n + 1
                ),
            ));
        }
        let lead = den[0];
        let den: Vec<f64> = den[1..].iter().map(|c| c / lead).collect();
        let mut num: Vec<f64> = num.iter().map(|c| c / lead).collect();
        // Long division by the monic denominator splits off the feedthrough.
        let direct = if num.len() == n + 1 {
            let d = num.remove(0);
            for (ni, di) in num.iter_mut().zip(&den) {
                *ni -= d * di;
            }
            d
        } else {
            0.0
        };
        let mut padded = vec![0.0; n - num.len()];
        padded.extend(num);
        Ok(TransferFunction {
            num: padded,
            den,
            direct,
            delay: non_negative("delay", delay)?,
        })
    }

    pub fn order(&self) -> usize {
        self.den.len()
    }

    /// G(0), infinite for a pole at the origin.
    pub fn dc_gain(&self) -> f64 {
        self.direct + self.num[self.order() - 1] / self.den[self.order() - 1]
    }

    /// The whole numerator over the monic denominator, descending powers, length n + 1:
    /// direct (s^n + den) + num.
    pub fn numerator(&self) -> Vec<f64> {
        let mut out = vec![self.direct];
        out.extend(self.den.iter().map(|d| self.direct * d));
        for (o, ni) in out[1..].iter_mut().zip(&self.num) {
            *o += ni;
        }
        out
    }

    /// Controllable canonical form: A is the companion matrix, B = e_n, C the numerator.
    pub fn state_space(&self) -> StateSpace {
        let n = self.order();
        let mut a = DMatrix::zeros(n, n);
        for i in 0..n - 1 {
            a[(i, i + 1)] = 1.0;
        }
        for j in 0..n {
            // Row n-1 holds -a0 .. -a_{n-1} for s^n + a_{n-1} s^{n-1} + ... + a0.
            a[(n - 1, j)] = -self.den[n - 1 - j];
        }
        let mut b = DVector::zeros(n);
        b[n - 1] = 1.0;
        let c = DVector::from_iterator(n, (0..n).map(|j| self.num[n - 1 - j]));
        StateSpace {
            a,
            b,
            c,
            feedthrough: self.direct,
            delay: self.delay,
        }
    }
}
