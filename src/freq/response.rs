//! The loop's frequency response L = C G, exactly as the simulators close the loop
//! (docs/model.md sections 2 and 3).
//!
//! Sampled view, z = e^{j w Ts}: the plant the simulators step,
//!     x\[k+1\] = Phi x\[k\] + Gamma_a u\[k-d-1\] + Gamma_b u\[k-d\],  y = c x,
//! is G(z) = c (zI - Phi)^-1 (Gamma_a z^-1 + Gamma_b) z^-d, its fractional delay included; the PID
//! of `sim64` (backward-Euler filtered derivative, integral including the current sample) is
//!     C(z) = kp + ki Ts z/(z-1) + kd (z-1)/((Tf+Ts) z - Tf),
//! times z^-1 in the Liu loop order (u\[k\] is the command computed at k-1). Derivative on the
//! measurement changes only the reference path C_r = kp + ki Ts z/(z-1) + beta kd (...), not L.
//!
//! Continuous view: the PID the user writes down, C(s) = kp + ki/s + kd s/(Tf s + 1), with
//! G(s) e^{-s L}, L the delay the delay mode keeps (d Ts + tau), and e^{-s Ts} more in the Liu
//! order, for comparison with the sampled view.

use nalgebra::{Complex, DMatrix, DVector};
use serde::Serialize;

use crate::control::controller::{Gains, LoopOrder};
use crate::error::{Error, Result};
use crate::plant::model::TransferFunction;
use crate::sim::scenario::Scenario;

pub type C64 = Complex<f64>;

/// Which loop the margins are of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    /// The sampled loop the simulators step (exact ZOH with the delay, the discrete PID).
    #[default]
    Sampled,
    /// C(s) G(s) e^{-sL} over a finite band.
    Continuous,
}

impl Domain {
    pub fn parse(s: &str) -> Result<Domain> {
        match s.trim().to_ascii_lowercase().as_str() {
            "sampled" => Ok(Domain::Sampled),
            "continuous" => Ok(Domain::Continuous),
            other => Err(Error::invalid(
                "domain",
                format!("unknown domain {other:?} (sampled or continuous)"),
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Domain::Sampled => "sampled",
            Domain::Continuous => "continuous",
        }
    }
}

#[derive(Debug, Clone)]
enum PlantModel {
    Sampled {
        /// I - Phi, so that zI - Phi = (z - 1) I + (I - Phi) keeps its accuracy near z = 1.
        i_minus_phi: DMatrix<f64>,
        gamma_a: DVector<f64>,
        gamma_b: DVector<f64>,
        c: DVector<f64>,
        d: usize,
    },
    Continuous {
        /// Descending powers, length n; the denominator is monic: s^n + den[0] s^{n-1} + ...
        num: Vec<f64>,
        den: Vec<f64>,
        delay: f64,
    },
}

/// The loop of one scenario in one view, gains supplied per evaluation.
#[derive(Debug, Clone)]
pub struct LoopModel {
    domain: Domain,
    plant: PlantModel,
    ts: f64,
    filter_tf: f64,
    liu: bool,
    beta: f64,
}

/// z - 1 at z = e^{j theta}, written so that it keeps full relative accuracy at small theta.
pub fn z_minus_one(theta: f64) -> C64 {
    let h = (0.5 * theta).sin();
    C64::new(-2.0 * h * h, theta.sin())
}

/// Horner's rule for a polynomial in descending powers at `x`.
fn horner(coeffs: impl Iterator<Item = f64>, x: C64) -> C64 {
    coeffs.fold(C64::new(0.0, 0.0), |acc, c| acc * x + c)
}

impl LoopModel {
    /// The sampled loop of `sc` (its plant as discretised, its controller).
    pub fn sampled(sc: &Scenario) -> Self {
        let p = &sc.plant;
        let n = p.order();
        LoopModel {
            domain: Domain::Sampled,
            plant: PlantModel::Sampled {
                i_minus_phi: DMatrix::identity(n, n) - &p.phi,
                gamma_a: p.gamma_a.clone(),
                gamma_b: p.gamma_b.clone(),
                c: p.c.clone(),
                d: p.d,
            },
            ts: p.ts,
            filter_tf: sc.controller.filter_tf,
            liu: sc.controller.loop_order == LoopOrder::Liu,
            beta: sc.controller.beta(),
        }
    }

    /// The continuous view of `sc`'s loop for its plant `tf`, with the delay `sc`'s delay mode
    /// keeps (d Ts + tau: the exact delay, its whole samples, or none).
    pub fn continuous(tf: &TransferFunction, sc: &Scenario) -> Self {
        let p = &sc.plant;
        LoopModel {
            domain: Domain::Continuous,
            plant: PlantModel::Continuous {
                num: tf.num.clone(),
                den: tf.den.clone(),
                delay: p.d as f64 * p.ts + p.tau,
            },
            ts: p.ts,
            filter_tf: sc.controller.filter_tf,
            liu: sc.controller.loop_order == LoopOrder::Liu,
            beta: sc.controller.beta(),
        }
    }

    pub fn domain(&self) -> Domain {
        self.domain
    }

    pub fn ts(&self) -> f64 {
        self.ts
    }

    /// pi / Ts: the sampled response is periodic in w and conjugate-symmetric about it.
    pub fn omega_nyquist(&self) -> f64 {
        std::f64::consts::PI / self.ts
    }

    /// The pure delay in the loop (s): what makes the phase rotate without end at high
    /// frequency. The hold's half sample is counted in the sampled view.
    pub fn loop_delay(&self) -> f64 {
        let liu = if self.liu { self.ts } else { 0.0 };
        match &self.plant {
            PlantModel::Sampled { d, .. } => (*d as f64 + 1.0) * self.ts + liu,
            PlantModel::Continuous { delay, .. } => delay + liu,
        }
    }

    /// The plant's frequency response at `w` rad/s.
    pub fn plant(&self, w: f64) -> C64 {
        match &self.plant {
            PlantModel::Sampled {
                i_minus_phi,
                gamma_a,
                gamma_b,
                c,
                d,
            } => {
                let theta = w * self.ts;
                let zm1 = z_minus_one(theta);
                let zinv = C64::from_polar(1.0, -theta);
                let n = c.len();
                let m = DMatrix::from_fn(n, n, |i, j| {
                    let v = C64::new(i_minus_phi[(i, j)], 0.0);
                    if i == j { v + zm1 } else { v }
                });
                let rhs = DVector::from_fn(n, |i, _| zinv * gamma_a[i] + gamma_b[i]);
                let x = match m.lu().solve(&rhs) {
                    Some(x) => x,
                    // A plant pole exactly on the unit circle at this frequency.
                    None => return C64::new(f64::INFINITY, 0.0),
                };
                let y: C64 = (0..n).map(|i| x[i] * c[i]).sum();
                y * C64::from_polar(1.0, -(*d as f64) * theta)
            }
            PlantModel::Continuous { num, den, delay } => {
                let s = C64::new(0.0, w);
                let nv = horner(num.iter().copied(), s);
                let dv = horner(std::iter::once(1.0).chain(den.iter().copied()), s);
                nv / dv * C64::from_polar(1.0, -w * delay)
            }
        }
    }

    /// [kp, ki, kd] terms of the controller at `w` for unit gains, in the loop's own form:
    /// `C = kp b[0] + ki b[1] + kd b[2]`. The gains enter linearly, which the batch evaluation
    /// uses (its tables are these times the plant).
    pub fn controller_basis(&self, w: f64) -> [C64; 3] {
        let one = C64::new(1.0, 0.0);
        match self.domain {
            Domain::Sampled => {
                let theta = w * self.ts;
                let z = C64::from_polar(1.0, theta);
                let zm1 = z_minus_one(theta);
                let tf = self.filter_tf;
                let lag = if self.liu { z.conj() } else { one };
                [
                    lag,
                    lag * z * self.ts / zm1,
                    lag * zm1 / (z * (tf + self.ts) - tf),
                ]
            }
            Domain::Continuous => {
                let s = C64::new(0.0, w);
                let lag = if self.liu {
                    C64::from_polar(1.0, -w * self.ts)
                } else {
                    one
                };
                [lag, lag / s, lag * s / (s * self.filter_tf + 1.0)]
            }
        }
    }

    /// C at `w` (the feedback path, which L is made of).
    pub fn controller(&self, g: Gains, w: f64) -> C64 {
        let b = self.controller_basis(w);
        b[0] * g.kp + b[1] * g.ki + b[2] * g.kd
    }

    /// C_r at `w`: the reference path (derivative weighted by beta: 0 on the measurement).
    pub fn reference_controller(&self, g: Gains, w: f64) -> C64 {
        let b = self.controller_basis(w);
        b[0] * g.kp + b[1] * g.ki + b[2] * (g.kd * self.beta)
    }

    /// L = C G at `w`.
    pub fn loop_gain(&self, g: Gains, w: f64) -> C64 {
        self.controller(g, w) * self.plant(w)
    }
}
