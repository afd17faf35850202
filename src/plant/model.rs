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
    /// Descending powers without the leading 1: `s^n + den[0] s^{n-1} + ... + den[n-1]`.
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

    /// Checks every parameter and returns the plant as a monic transfer function: strictly proper,
    /// or biproper for a process model with a zero (P1DZ).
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
        match self {
            Plant::P1DZ { .. } | Plant::P2DZ { .. } => TransferFunction::proper(&num, &den, delay),
            _ => TransferFunction::new(&num, &den, delay),
        }
    }

    /// The realisation every simulator and the identification fit step: the transfer function in
    /// controllable canonical form, with the direct feedthrough of a biproper process model.
    pub fn state_space(&self) -> Result<StateSpace> {
        Ok(self.transfer_function()?.state_space())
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
    /// strictly proper and of order 1..=4 (a transfer-function plant with a direct feedthrough is
    /// refused; the process model P1DZ has one, see [`TransferFunction::proper`]).
    pub fn new(num: &[f64], den: &[f64], delay: f64) -> Result<Self> {
        let tf = Self::proper(num, den, delay)?;
        if tf.direct != 0.0 {
            return Err(Error::invalid(
                "transfer function",
                "must be strictly proper (numerator degree below denominator degree)",
            ));
        }
        Ok(tf)
    }

    /// As [`TransferFunction::new`], but a biproper function (numerator degree = denominator
    /// degree) is split into its feedthrough and a strictly proper rest. The simulators sample the
    /// feedthrough with one more state (docs/model.md section 2), so a biproper function may have
    /// order 3 at most.
    pub fn proper(num: &[f64], den: &[f64], delay: f64) -> Result<Self> {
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
