//! Classical margins of the loop, every crossing collected as MATLAB's `allmargin` and
//! python-control's `stability_margins(returnall=True)` do, the worst reported as they do:
//! the gain margin closest to 1 (minimum |ln GM|), the phase margin smallest in magnitude
//! (python-control 0.10, `control/margins.py`), the smallest delay margin. Also the peak
//! sensitivities Ms = max |1/(1+L)| and Mt = max |L/(1+L)|, the closed-loop bandwidth, closed-loop
//! stability from the eigenvalues of the sampled loop, and the Nyquist count.
//!
//! Everything is found on a dense grid (`grid::warped`, step [`GRID_DU`] in u) and then refined on
//! the exact response: crossings by Brent's root finder to machine precision in w, peaks by Brent's
//! minimiser of |1 + L|^2 (the peak value is then exact to about eps).

use serde::Serialize;

use crate::control::controller::Gains;
use crate::error::{Error, Result, positive};
use crate::freq::constraints::{Constraints, Verdict};
use crate::freq::grid;
use crate::freq::nyquist::{self, Nyquist, OpenLoop};
use crate::freq::response::{C64, Domain, LoopModel};
use crate::freq::solve;
use crate::sim::scenario::Scenario;
use crate::sim::stability as robust;

/// Grid step in u = ln w + w/w_c for the f64 analysis: 100 points per unit of ln w (230 a decade).
/// Two crossings closer than that can be missed; anything else is found and refined.
pub const GRID_DU: f64 = 0.01;

/// The band reaches this many decades below its top (and at least 1e-3 of the slowest plant pole
/// below that), so that the low-frequency crossings of slow integral action are inside it.
pub const BAND_DECADES: f64 = 7.0;

/// MATLAB's `bandwidth`: the first frequency where the gain drops 3 dB below its DC value.
const BANDWIDTH_LEVEL: f64 = 0.707_945_784_384_137_9; // 10^(-3/20)

/// A gain crossover |L| = 1 and its phase margin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GainCrossover {
    pub omega: f64,
    /// arg L + 180 deg, wrapped into [-180, 180).
    pub phase_margin_deg: f64,
    /// The least added delay that moves this crossing onto -1: the phase margin (plus 360 deg
    /// when negative) in radians over the crossover frequency. In the sampled loop exact for
    /// delays in whole samples (z^-m rotates L by m w Ts).
    pub delay_margin_s: f64,
}

/// A phase crossover (L real and negative) and its gain margin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PhaseCrossover {
    pub omega: f64,
    /// 1 / |L|.
    pub gain_margin: f64,
    pub gain_margin_db: f64,
}

/// Everything [`Analysis::margins`] finds. `None`: no such crossing in the band (MATLAB and
/// python-control report inf).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Margins {
    pub domain: Domain,
    pub gain_margin: Option<f64>,
    pub gain_margin_db: Option<f64>,
    pub phase_crossover_rad_s: Option<f64>,
    pub phase_margin_deg: Option<f64>,
    pub gain_crossover_rad_s: Option<f64>,
    pub delay_margin_s: Option<f64>,
    pub ms: f64,
    pub ms_rad_s: f64,
    pub mt: f64,
    pub mt_rad_s: f64,
    /// -3 dB bandwidth of the reference-to-output loop C_r G / (1 + L).
    pub bandwidth_rad_s: Option<f64>,
    /// Every closed-loop pole of the sampled loop strictly inside the unit circle.
    pub stable: bool,
    pub spectral_radius: f64,
    /// The Nyquist criterion on the sampled loop (full band only).
    pub nyquist: Option<Nyquist>,
    pub band_rad_s: [f64; 2],
    pub gain_crossovers: Vec<GainCrossover>,
    pub phase_crossovers: Vec<PhaseCrossover>,
}

/// One scenario's loop on its grid, ready for any gains: the plant's response and the controller's
/// unit-gain terms are computed once.
#[derive(Debug, Clone)]
pub struct Analysis {
    scenario: Scenario,
    model: LoopModel,
    omega: Vec<f64>,
    /// [b0 G, b1 G, b2 G] per grid point: L = kp t0 + ki t1 + kd t2.
    tables: Vec<[C64; 3]>,
    open_loop: OpenLoop,
    full_band: bool,
}

fn gm_db(gm: f64) -> f64 {
    20.0 * gm.log10()
}

/// The gain margin closest to 1 (least |ln GM|), as MATLAB's `margin` reports it.
fn worst_gain_margin(all: &[PhaseCrossover]) -> Option<&PhaseCrossover> {
    all.iter().min_by(|a, b| {
        a.gain_margin
            .ln()
            .abs()
            .total_cmp(&b.gain_margin.ln().abs())
    })
}

impl Analysis {
    /// The sampled loop of `sc` over [w_lo, pi/Ts] (or up to `omega_max`).
    pub fn sampled(sc: &Scenario, omega_max: Option<f64>) -> Result<Self> {
        Analysis::new(LoopModel::sampled(sc), sc, omega_max)
    }

    /// The loop `model` (of `sc`) over its band: up to pi/Ts, or `omega_max` (for the sampled
    /// view at most pi/Ts, beyond which its response repeats).
    pub fn new(model: LoopModel, sc: &Scenario, omega_max: Option<f64>) -> Result<Self> {
        let nyq = model.omega_nyquist();
        let hi = match omega_max {
            Some(w) => positive("omega-max", w)?,
            None => nyq,
        };
        if model.domain() == Domain::Sampled && hi > nyq * (1.0 + 1e-12) {
            return Err(Error::invalid(
                "omega-max",
                format!(
                    "{hi} rad/s is above pi/Ts = {nyq} rad/s, where the sampled response repeats"
                ),
            ));
        }
        let hi = if model.domain() == Domain::Sampled {
            hi.min(nyq)
        } else {
            hi
        };
        let full_band = model.domain() == Domain::Sampled && hi == nyq;
        let open_loop = nyquist::open_loop(sc);
        let mut lo = hi * 10f64.powf(-BAND_DECADES);
        if let Some(slow) = open_loop.slowest_pole_rad_s {
            lo = lo.min(1e-3 * slow);
        }
        let delay = model.loop_delay();
        let wc = if delay > 0.0 {
            1.0 / delay
        } else {
            f64::INFINITY
        };
        let omega = grid::warped(lo, hi, wc, GRID_DU);
        let tables = omega
            .iter()
            .map(|&w| {
                let g = model.plant(w);
                let b = model.controller_basis(w);
                [b[0] * g, b[1] * g, b[2] * g]
            })
            .collect();
        Ok(Analysis {
            scenario: sc.clone(),
            model,
            omega,
            tables,
            open_loop,
            full_band,
        })
    }

    pub fn model(&self) -> &LoopModel {
        &self.model
    }

    pub fn omega(&self) -> &[f64] {
        &self.omega
    }

    pub fn open_loop(&self) -> &OpenLoop {
        &self.open_loop
    }

    /// L on the grid.
    pub fn loop_on_grid(&self, g: Gains) -> Vec<C64> {
        let mut l: Vec<C64> = self
            .tables
            .iter()
            .map(|t| t[0] * g.kp + t[1] * g.ki + t[2] * g.kd)
            .collect();
        if self.full_band {
            // L(e^{j pi}) is real; keep rounding from inventing a phase crossing there.
            if let Some(last) = l.last_mut() {
                last.im = 0.0;
            }
        }
        l
    }

    /// The reference-to-output loop C_r G / (1 + L) on the grid.
    fn reference_on_grid(&self, g: Gains, l: &[C64]) -> Vec<C64> {
        let beta_kd = g.kd * self.model_beta();
        self.tables
            .iter()
            .zip(l)
            .map(|(t, l)| (t[0] * g.kp + t[1] * g.ki + t[2] * beta_kd) / (l + 1.0))
            .collect()
    }

    fn model_beta(&self) -> f64 {
        self.scenario.controller.beta()
    }

    /// L at any frequency, from the exact response.
    pub fn loop_at(&self, g: Gains, w: f64) -> C64 {
        self.model.loop_gain(g, w)
    }

    /// (Ms, its frequency): the grid peak of |1/(1+L)| refined by Brent's minimiser of |1+L|^2 in
    /// ln w around each grid maximum within a factor 2 of the largest.
    pub fn peak_sensitivity(&self, g: Gains) -> (f64, f64) {
        self.peak_sensitivity_on(g, &self.loop_on_grid(g))
    }

    /// [`Analysis::peak_sensitivity`] from L on the grid, `l`.
    fn peak_sensitivity_on(&self, g: Gains, l: &[C64]) -> (f64, f64) {
        let s: Vec<f64> = l.iter().map(|l| 1.0 / (l + 1.0).norm()).collect();
        self.refine_peak(&s, |w| 1.0 / (self.loop_at(g, w) + 1.0).norm())
    }

    /// (Mt, its frequency), as [`Analysis::peak_sensitivity`] for |L/(1+L)|.
    pub fn peak_complementary(&self, g: Gains) -> (f64, f64) {
        self.peak_complementary_on(g, &self.loop_on_grid(g))
    }

    fn peak_complementary_on(&self, g: Gains, l: &[C64]) -> (f64, f64) {
        let t: Vec<f64> = l.iter().map(|l| (l / (l + 1.0)).norm()).collect();
        self.refine_peak(&t, |w| {
            let l = self.loop_at(g, w);
            (l / (l + 1.0)).norm()
        })
    }

    fn refine_peak(&self, v: &[f64], f: impl Fn(f64) -> f64) -> (f64, f64) {
        let n = v.len();
        let top = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !top.is_finite() {
            // 1 + L = 0 on the grid, or a plant pole on it.
            let i = v.iter().position(|x| !x.is_finite()).unwrap_or(0);
            return (f64::INFINITY, self.omega[i]);
        }
        let x = |i: usize| self.omega[i].ln();
        let mut best = (
            top,
            self.omega[v.iter().position(|&y| y == top).unwrap_or(0)],
        );
        for i in 0..n {
            let left = if i == 0 { f64::NEG_INFINITY } else { v[i - 1] };
            let right = if i + 1 == n {
                f64::NEG_INFINITY
            } else {
                v[i + 1]
            };
            if v[i] < left || v[i] < right || v[i] < 0.5 * top {
                continue;
            }
            let (a, b) = (x(i.saturating_sub(1)), x((i + 1).min(n - 1)));
            let (xm, neg) = solve::minimum(|x| -f(x.exp()), a, b, 0.0);
            let (peak, at) = (-neg, xm.exp());
            if peak > best.0 {
                best = (peak, at);
            }
        }
        best
    }

    /// The Nyquist criterion on the sampled loop (open-loop poles counted); `None` for the
    /// continuous view, a band short of pi/Ts, or plant poles on the unit circle away from 1.
    pub fn nyquist(&self, g: Gains) -> Option<Nyquist> {
        self.nyquist_on(g, &self.loop_on_grid(g))
    }

    /// [`Analysis::nyquist`] from L on the grid, `l`.
    fn nyquist_on(&self, g: Gains, l: &[C64]) -> Option<Nyquist> {
        if !self.full_band {
            return None;
        }
        nyquist::count(&self.model, &self.open_loop, g, &self.omega, l)
    }

    /// Every margin of `g`'s loop.
    pub fn margins(&self, g: Gains) -> Margins {
        let l = self.loop_on_grid(g);
        let n = l.len();
        let gain_crossovers = self.gain_crossovers(g, &l);
        let phase_crossovers = self.phase_crossovers(g, &l);
        let worst_gm = worst_gain_margin(&phase_crossovers);
        let worst_pm = gain_crossovers.iter().min_by(|a, b| {
            a.phase_margin_deg
                .abs()
                .total_cmp(&b.phase_margin_deg.abs())
        });
        let dm = gain_crossovers
            .iter()
            .map(|c| c.delay_margin_s)
            .min_by(f64::total_cmp);

        let (ms, ms_rad_s) = self.peak_sensitivity_on(g, &l);
        let (mt, mt_rad_s) = self.peak_complementary_on(g, &l);
        let bandwidth_rad_s = self.bandwidth(g, &l);
        let spectral_radius = robust::spectral_radius(&self.scenario, g);
        Margins {
            domain: self.model.domain(),
            gain_margin: worst_gm.map(|c| c.gain_margin),
            gain_margin_db: worst_gm.map(|c| c.gain_margin_db),
            phase_crossover_rad_s: worst_gm.map(|c| c.omega),
            phase_margin_deg: worst_pm.map(|c| c.phase_margin_deg),
            gain_crossover_rad_s: worst_pm.map(|c| c.omega),
            delay_margin_s: dm,
            ms,
            ms_rad_s,
            mt,
            mt_rad_s,
            bandwidth_rad_s,
            stable: robust::stable_at(g, spectral_radius),
            spectral_radius,
            nyquist: self.nyquist_on(g, &l),
            band_rad_s: [self.omega[0], self.omega[n - 1]],
            gain_crossovers,
            phase_crossovers,
        }
    }

    /// Whether `g`'s loop meets `c`: `c.check(&self.margins(g))`, from only the figures `c`
    /// reads (the closed-loop poles, and Ms, the gain crossovers or the phase crossovers where
    /// it limits them). What a search checks of every candidate before the winner's full
    /// report: under an Ms limit on the paper's loop it costs a quarter of
    /// [`Analysis::margins`].
    pub fn verdict(&self, c: &Constraints, g: Gains) -> Verdict {
        let l = self.loop_on_grid(g);
        let ms = if c.ms_max.is_some() {
            self.peak_sensitivity_on(g, &l).0
        } else {
            f64::NAN
        };
        let gain_crossovers = if c.pm_min.is_some() {
            self.gain_crossovers(g, &l)
        } else {
            Vec::new()
        };
        let gm = if c.gm_min.is_some() {
            worst_gain_margin(&self.phase_crossovers(g, &l)).map(|p| p.gain_margin)
        } else {
            None
        };
        c.verdict(
            robust::is_stable(&self.scenario, g),
            ms,
            &gain_crossovers,
            gm,
        )
    }

    /// Every gain crossover of `g`'s loop, from L on the grid `l`.
    fn gain_crossovers(&self, g: Gains, l: &[C64]) -> Vec<GainCrossover> {
        let n = l.len();
        let lf = |w: f64| self.loop_at(g, w);
        let mut gain_crossovers = Vec::new();
        let above: Vec<bool> = l.iter().map(|l| l.norm() >= 1.0).collect();
        for i in 0..n - 1 {
            if above[i] != above[i + 1] {
                let w = solve::root(|w| lf(w).norm().ln(), self.omega[i], self.omega[i + 1], 0.0);
                let deg = lf(w).arg().to_degrees();
                let pm = deg.rem_euclid(360.0) - 180.0;
                let lead = if pm >= 0.0 { pm } else { pm + 360.0 };
                gain_crossovers.push(GainCrossover {
                    omega: w,
                    phase_margin_deg: pm,
                    delay_margin_s: lead.to_radians() / w,
                });
            }
        }
        gain_crossovers
    }

    /// Every phase crossover of `g`'s loop (w = 0 and pi/Ts included where L is real and
    /// negative there), from L on the grid `l`.
    fn phase_crossovers(&self, g: Gains, l: &[C64]) -> Vec<PhaseCrossover> {
        let n = l.len();
        let lf = |w: f64| self.loop_at(g, w);
        let mut phase_crossovers = Vec::new();
        let mut push_pc = |w: f64, lw: C64| {
            let gm = 1.0 / lw.norm();
            phase_crossovers.push(PhaseCrossover {
                omega: w,
                gain_margin: gm,
                gain_margin_db: gm_db(gm),
            });
        };
        // L(0) is finite and real without integral action and integrating plant: a negative one
        // is a phase crossover at w = 0, as MATLAB's margin reports it.
        if g.ki == 0.0 && self.open_loop.integrators == 0 {
            let l0 = self.model.plant(0.0) * g.kp;
            if l0.re < 0.0 && l0.re.is_finite() {
                push_pc(0.0, l0);
            }
        }
        let last = if self.full_band { n - 1 } else { n };
        let upper: Vec<bool> = l.iter().map(|l| l.im >= 0.0).collect();
        for i in 0..last.saturating_sub(1) {
            if upper[i] != upper[i + 1] {
                let w = solve::root(
                    |w| {
                        let v = lf(w);
                        v.im / v.norm()
                    },
                    self.omega[i],
                    self.omega[i + 1],
                    0.0,
                );
                let lw = lf(w);
                if lw.re < 0.0 {
                    push_pc(w, lw);
                }
            }
        }
        if self.full_band && l[n - 1].re < 0.0 {
            push_pc(self.omega[n - 1], l[n - 1]);
        }
        phase_crossovers
    }

    /// The first frequency where |C_r G / (1 + L)| falls 3 dB below its DC value.
    fn bandwidth(&self, g: Gains, l: &[C64]) -> Option<f64> {
        let t = self.reference_on_grid(g, l);
        // The DC value: 1 with an integrator in the loop (C_r and C share ki and kp), else
        // kp G(0) / (1 + kp G(0)).
        let dc = if g.ki != 0.0 || self.open_loop.integrators > 0 {
            1.0
        } else {
            let l0 = self.model.plant(0.0).re * g.kp;
            (l0 / (1.0 + l0)).abs()
        };
        if !(dc.is_finite() && dc > 0.0) {
            return None;
        }
        let level = dc * BANDWIDTH_LEVEL;
        let i = t.iter().position(|t| t.norm() < level)?;
        if i == 0 {
            return Some(self.omega[0]);
        }
        let beta_kd = g.kd * self.model_beta();
        let f = |w: f64| {
            let gr = Gains::new(g.kp, beta_kd, g.ki);
            let tr = self.model.loop_gain(gr, w) / (self.loop_at(g, w) + 1.0);
            tr.norm() - level
        };
        Some(solve::root(f, self.omega[i - 1], self.omega[i], 0.0))
    }
}
