//! Goodness of fit (MATLAB's definitions) and the report: text table, JSON, `--out` model file and
//! the figure of data against every model with the residuals (the paper's Fig. 8/9).

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;
use serde_json::{Value, json};

use crate::error::Result;
use crate::identify::data::Prepared;
use crate::identify::{Arx, Fitted, Identification, Model, resid};
use crate::io::plot::{Panel, Series, render_panels};
use crate::plant::model::Plant;

/// How the winner is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Criterion {
    /// Lowest Akaike information criterion.
    #[default]
    Aic,
    /// Lowest final prediction error.
    Fpe,
    /// Highest fit percent.
    Fit,
}

/// Figures of merit of one model on the record, from its simulated (not predicted) output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stats {
    /// 100 (1 - ||y - yhat|| / ||y - mean(y)||) (MATLAB `compare`/`goodnessOfFit` 'NRMSE').
    pub fit_percent: f64,
    /// Mean squared error V = ||y - yhat||^2 / N.
    pub mse: f64,
    /// Akaike's final prediction error V (1 + np/N) / (1 - np/N).
    pub fpe: f64,
    /// MATLAB's raw AIC: N ln V + 2 np + N (ln(2 pi) + 1).
    pub aic: f64,
    pub n_params: usize,
    pub samples: usize,
}

/// MATLAB's fit percent; -inf when the model output is not finite, NaN for a constant `y`.
pub fn fit_percent(y: &[f64], yhat: &[f64]) -> f64 {
    let n = y.len() as f64;
    let mean = y.iter().sum::<f64>() / n;
    let err = y
        .iter()
        .zip(yhat)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    let spread = y.iter().map(|a| (a - mean).powi(2)).sum::<f64>().sqrt();
    if !err.is_finite() {
        return f64::NEG_INFINITY;
    }
    100.0 * (1.0 - err / spread)
}

pub fn stats(y: &[f64], yhat: &[f64], n_params: usize) -> Stats {
    let n = y.len();
    let nf = n as f64;
    let sse: f64 = y.iter().zip(yhat).map(|(a, b)| (a - b).powi(2)).sum();
    let mse = if sse.is_finite() {
        sse / nf
    } else {
        f64::INFINITY
    };
    let r = n_params as f64 / nf;
    let fpe = if r < 1.0 {
        mse * (1.0 + r) / (1.0 - r)
    } else {
        f64::INFINITY
    };
    let aic = nf * mse.max(f64::MIN_POSITIVE).ln()
        + 2.0 * n_params as f64
        + nf * ((2.0 * std::f64::consts::PI).ln() + 1.0);
    Stats {
        fit_percent: fit_percent(y, yhat),
        mse,
        fpe,
        aic,
        n_params,
        samples: n,
    }
}

impl Criterion {
    /// Index of the best of `stats` (lower is better for AIC/FPE, higher for fit).
    pub fn best(self, stats: &[Stats]) -> Option<usize> {
        let key = |s: &Stats| match self {
            Criterion::Aic => s.aic,
            Criterion::Fpe => s.fpe,
            Criterion::Fit => -s.fit_percent,
        };
        // Equal scores (nested models at the same optimum) go to the one with fewer parameters.
        let same = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0);
        let mut best: Option<usize> = None;
        for i in (0..stats.len()).filter(|&i| key(&stats[i]).is_finite()) {
            best = match best {
                None => Some(i),
                Some(b) => {
                    let (ki, kb) = (key(&stats[i]), key(&stats[b]));
                    let better = if same(ki, kb) {
                        stats[i].n_params < stats[b].n_params
                    } else {
                        ki < kb
                    };
                    Some(if better { i } else { b })
                }
            };
        }
        best
    }

    pub fn name(self) -> &'static str {
        match self {
            Criterion::Aic => "AIC",
            Criterion::Fpe => "FPE",
            Criterion::Fit => "fit",
        }
    }
}

/// Parameters as "Name=value" with units.
pub fn parameters(m: &Fitted, data: &Prepared) -> String {
    let gain_unit = gain_unit(data);
    match &m.model {
        Model::Process { plant, level } => {
            let mut s = String::new();
            for (k, val) in plant_parameters(plant) {
                let unit = match k {
                    "Kp" => format!(" {gain_unit}"),
                    "Zeta" => String::new(),
                    _ => " s".into(),
                };
                let _ = write!(s, "{k}={}{unit}  ", fmt_num(val));
            }
            if let Some(l) = level {
                let _ = write!(s, "level={}", fmt_num(*l));
            }
            s.trim_end().to_string()
        }
        Model::Arx(a) => {
            let list = |v: &[f64]| v.iter().map(|x| fmt_num(*x)).collect::<Vec<_>>().join(" ");
            format!(
                "A=[1 {}]  B=[{}]  nk={}",
                list(&a.a),
                list(&a.b),
                a.orders.nk
            )
        }
    }
}

/// Output unit per input unit, e.g. "deg/(N m)".
pub fn gain_unit(data: &Prepared) -> String {
    let wrap = |s: &str| {
        if s.contains([' ', '/', '*']) {
            format!("({s})")
        } else {
            s.to_string()
        }
    };
    format!("{}/{}", data.output_name, wrap(&data.input_name))
}

/// A process model's parameters in MATLAB's order (gain, lags, zero, delay).
pub fn plant_parameters(p: &Plant) -> Vec<(&'static str, f64)> {
    match *p {
        Plant::P1D { kp, tp1, td } => vec![("Kp", kp), ("Tp1", tp1), ("Td", td)],
        Plant::P1DZ { kp, tp1, tz, td } => vec![("Kp", kp), ("Tp1", tp1), ("Tz", tz), ("Td", td)],
        Plant::P2D { kp, tp1, tp2, td } => vec![("Kp", kp), ("Tp1", tp1), ("Tp2", tp2), ("Td", td)],
        Plant::P2DZ {
            kp,
            tp1,
            tp2,
            tz,
            td,
        } => {
            vec![
                ("Kp", kp),
                ("Tp1", tp1),
                ("Tp2", tp2),
                ("Tz", tz),
                ("Td", td),
            ]
        }
        Plant::P2DU { kp, tw, zeta, td } => {
            vec![("Kp", kp), ("Tw", tw), ("Zeta", zeta), ("Td", td)]
        }
        Plant::P3D {
            kp,
            tp1,
            tp2,
            tp3,
            td,
        } => {
            vec![
                ("Kp", kp),
                ("Tp1", tp1),
                ("Tp2", tp2),
                ("Tp3", tp3),
                ("Td", td),
            ]
        }
        Plant::Tf { delay, .. } => vec![("Td", delay)],
    }
}

fn fmt_num(v: f64) -> String {
    if v == 0.0 || (1e-3..1e5).contains(&v.abs()) {
        format!("{}", (v * 1e6).round() / 1e6)
    } else {
        format!("{v:.6e}")
    }
}

/// "white, indep." or which residual test fails.
fn resid_verdict(m: &Fitted) -> String {
    match &m.residuals {
        None => "-".into(),
        Some(r) => match (r.whiteness.pass, r.independence.is_none_or(|t| t.pass)) {
            (true, true) => "pass".into(),
            (false, true) => "not white".into(),
            (true, false) => "corr. with u".into(),
            (false, false) => "fail both".into(),
        },
    }
}

/// The text table: one line per model, the winner marked with '*'.
pub fn table(id: &Identification, data: &Prepared) -> String {
    let mut out = String::new();
    let val = id.validation.is_some();
    let fmt_fit = |f: f64| {
        if f.is_finite() {
            format!("{f:.3}")
        } else {
            "unstable".into()
        }
    };
    let _ = writeln!(
        out,
        "{:<14} {:>9}{} {:>12} {:>12} {:>12} {:>3} {:>12}  parameters",
        "model",
        "fit %",
        if val {
            format!(" {:>9}", "val. fit %")
        } else {
            String::new()
        },
        "MSE",
        "FPE",
        "AIC",
        "np",
        "residuals"
    );
    for (i, m) in id.models.iter().enumerate() {
        let mark = if i == id.winner { " *" } else { "" };
        let s = &m.stats;
        let vcol = match (&m.validation, val) {
            (Some(v), _) => format!(" {:>10}", fmt_fit(v.stats.fit_percent)),
            (None, true) => format!(" {:>10}", "-"),
            (None, false) => String::new(),
        };
        let _ = writeln!(
            out,
            "{:<14} {:>9}{} {:>12.5e} {:>12.5e} {:>12.3} {:>3} {:>12}  {}",
            format!("{}{mark}", m.name),
            fmt_fit(s.fit_percent),
            vcol,
            s.mse,
            s.fpe,
            s.aic,
            s.n_params,
            resid_verdict(m),
            parameters(m, data)
        );
    }
    for n in &id.notes {
        let _ = writeln!(out, "note: {n}");
    }
    let on = match &id.validation {
        Some(v) => format!(
            "* winner by fit % on the validation data ({} samples{}); fit, MSE, FPE and AIC from the simulated output on the {} estimation samples",
            v.y.len(),
            if v.kind == "split" {
                ", the rest of the record"
            } else {
                ", a second record"
            },
            id.estimation_samples
        ),
        None => format!(
            "* winner by {} (fit, MSE, FPE and AIC from the simulated output)",
            id.select.name()
        ),
    };
    let _ = writeln!(out, "{on}");
    let _ = writeln!(
        out,
        "residuals: Ljung-Box whiteness and the input cross-correlation test at the {} % level, {} lags, on the {} data",
        resid::ALPHA * 100.0,
        id.models
            .iter()
            .find_map(|m| m.residuals.as_ref().map(|r| r.lags))
            .unwrap_or(resid::DEFAULT_LAGS),
        if id.validation.is_some() {
            "validation"
        } else {
            "estimation"
        }
    );
    out
}

fn model_json(m: &Fitted, winner: bool) -> Value {
    let (plant, arx, level) = match &m.model {
        Model::Process { plant, level } => (
            serde_json::to_value(plant).unwrap_or(Value::Null),
            Value::Null,
            *level,
        ),
        Model::Arx(a) => (Value::Null, arx_json(a), None),
    };
    json!({
        "name": m.name,
        "winner": winner,
        "plant": plant,
        "arx": arx,
        "level": level,
        "fit_percent": finite_or_null(m.stats.fit_percent),
        "mse": finite_or_null(m.stats.mse),
        "fpe": finite_or_null(m.stats.fpe),
        "aic": finite_or_null(m.stats.aic),
        "parameters": m.stats.n_params,
        "evaluations": m.evaluations,
        "validation": m.validation.as_ref().map(|v| json!({
            "fit_percent": finite_or_null(v.stats.fit_percent),
            "mse": finite_or_null(v.stats.mse),
            "samples": v.stats.samples,
            "level": v.level,
        })),
        "residuals": m.residuals.as_ref().map(resid_json),
    })
}

fn resid_json(r: &resid::Analysis) -> Value {
    let test = |t: &resid::Test| {
        json!({
            "statistic": finite_or_null(t.statistic),
            "dof": t.dof,
            "p_value": finite_or_null(t.p_value),
            "pass": t.pass,
        })
    };
    json!({
        "samples": r.samples,
        "lags": r.lags,
        "autocorrelation": r.autocorrelation,
        "cross_correlation": r.cross_correlation,
        "auto_band": r.auto_band,
        "cross_band": r.cross_band,
        "whiteness": test(&r.whiteness),
        "independence": r.independence.as_ref().map(test),
        "pass": r.pass(),
    })
}

/// An ARX model as MATLAB's idpoly writes it: A = [1 a1 ...], B = [0 ... 0 b1 ...] (nk leading
/// zeros), with the orders and the sample time.
pub fn arx_json(a: &Arx) -> Value {
    let mut b = vec![0.0; a.orders.nk];
    b.extend(&a.b);
    let mut av = vec![1.0];
    av.extend(&a.a);
    json!({
        "type": "ARX",
        "A": av,
        "B": b,
        "na": a.orders.na,
        "nb": a.orders.nb,
        "nk": a.orders.nk,
        "Ts": a.ts,
    })
}

fn finite_or_null(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

fn data_json(data: &Prepared) -> Value {
    json!({
        "samples": data.len(),
        "ts": data.ts,
        "t_start": data.t[0],
        "t_end": data.t[data.len() - 1],
        "first_change": data.first_change,
        "input": data.input_name,
        "output": data.output_name,
        "offset": data.offset,
        "input_offset": data.u_offset,
        "output_offset": data.y_offset,
        "input_rest": data.u_init,
    })
}

/// Everything as one JSON object.
pub fn to_json(id: &Identification, data: &Prepared) -> Value {
    json!({
        "command": "identify",
        "data": data_json(data),
        "estimation_samples": id.estimation_samples,
        "validation": id.validation.as_ref().map(|v| json!({
            "kind": v.kind,
            "samples": v.y.len(),
            "start": v.start,
        })),
        "select": if id.chosen_on_validation { json!("validation fit") } else { json!(id.select) },
        "winner": id.models[id.winner].name,
        "models": id.models.iter().enumerate().map(|(i, m)| model_json(m, i == id.winner)).collect::<Vec<_>>(),
        "arx_delays": id.arx.as_ref().map(|a| a.delays.iter().map(|(nk, loss)| json!({"nk": nk, "loss": loss})).collect::<Vec<_>>()),
        "arx_orders_tried": id.arx.as_ref().map(|a| a.tried.clone()),
        "notes": id.notes,
    })
}

/// The `--out` object of one model. A process model is the plant `--plant FILE` reads, with its
/// figures of merit; an ARX model is a discrete model under `discrete_model`, which the commands
/// that simulate refuse (they need a continuous plant).
pub fn model_file(m: &Fitted, id: &Identification, data: &Prepared) -> Value {
    let mut v = json!({
        "structure": m.name,
        "winner": id.models[id.winner].name == m.name,
        "fit_percent": finite_or_null(m.stats.fit_percent),
        "validation_fit_percent": m.validation.as_ref().map(|v| finite_or_null(v.stats.fit_percent)),
        "mse": finite_or_null(m.stats.mse),
        "fpe": finite_or_null(m.stats.fpe),
        "aic": finite_or_null(m.stats.aic),
        "residuals_pass": m.residuals.as_ref().map(|r| r.pass()),
        "gain_unit": gain_unit(data),
        "data": data_json(data),
    });
    match &m.model {
        Model::Process { plant, level } => {
            v["plant"] = serde_json::to_value(plant).unwrap_or(Value::Null);
            v["level"] = json!(level);
        }
        Model::Arx(a) => {
            v["discrete_model"] = arx_json(a);
        }
    }
    v
}

/// At most `max` points of (x, y): the minimum and maximum of each bucket, so that a long
/// record draws as it looks.
fn thin(x: &[f64], y: &[f64], max: usize) -> (Vec<f64>, Vec<f64>) {
    let n = x.len().min(y.len());
    if n <= max {
        return (x[..n].to_vec(), y[..n].to_vec());
    }
    let buckets = (max / 2).max(1);
    let mut xs = Vec::with_capacity(2 * buckets);
    let mut ys = Vec::with_capacity(2 * buckets);
    for b in 0..buckets {
        let lo = b * n / buckets;
        let hi = ((b + 1) * n / buckets).max(lo + 1);
        let (mut imin, mut imax) = (lo, lo);
        for i in lo..hi {
            if y[i] < y[imin] {
                imin = i;
            }
            if y[i] > y[imax] {
                imax = i;
            }
        }
        for i in [imin.min(imax), imin.max(imax)] {
            xs.push(x[i]);
            ys.push(y[i]);
        }
    }
    (xs, ys)
}

const PLOT_POINTS: usize = 4000;

fn series(name: impl Into<String>, x: &[f64], y: &[f64], color: usize) -> Series {
    let (xs, ys) = thin(x, y, PLOT_POINTS);
    Series::new(name, &xs, &ys, color)
}

/// Data against every model's output, the residuals y - yhat, and the residual analysis: the
/// autocorrelation and the cross-correlation with past inputs, each with its 99 % band. On
/// validation data when there are some. Written atomically.
pub fn plot(path: &Path, id: &Identification, data: &Prepared) -> Result<()> {
    crate::io::output::write_bytes(path, &render_plot(path, id, data)?)
}

/// [`plot`] as the bytes of the file `path` names (.svg or .png).
pub fn render_plot(path: &Path, id: &Identification, data: &Prepared) -> Result<Vec<u8>> {
    let on_validation = id.validation.is_some();
    let (t, y): (&[f64], &[f64]) = match &id.validation {
        Some(v) => (&v.t, &v.y),
        None => (&data.t, &data.y),
    };
    let yhat_of = |m: &Fitted| -> Vec<f64> {
        if on_validation {
            m.validation
                .as_ref()
                .map_or_else(Vec::new, |c| c.yhat.clone())
        } else {
            m.yhat.clone()
        }
    };
    let which = if id.validation.is_some() {
        "validation data"
    } else {
        "estimation data"
    };
    let mut fits = vec![series(format!("data {}", data.output_name), t, y, 7)];
    let mut resid_series = Vec::new();
    let mut auto = Vec::new();
    let mut cross = Vec::new();
    let mut band = (0.0f64, 0.0f64, 0usize);
    for (i, m) in id.models.iter().enumerate() {
        let mark = if i == id.winner { " *" } else { "" };
        let yh = yhat_of(m);
        let fit = match (&m.validation, id.validation.is_some()) {
            (Some(v), true) => v.stats.fit_percent,
            _ => m.stats.fit_percent,
        };
        fits.push(series(format!("{}{mark} ({fit:.2} %)", m.name), t, &yh, i).dashed());
        let r: Vec<f64> = y.iter().zip(&yh).map(|(a, b)| a - b).collect();
        resid_series.push(series(m.name.clone(), t, &r, i));
        if let Some(a) = &m.residuals {
            let lags: Vec<f64> = (0..=a.lags).map(|k| k as f64).collect();
            let verdict = if a.pass() { "pass" } else { "fail" };
            auto.push(Series::new(
                format!("{} (p = {:.3}, {verdict})", m.name, a.whiteness.p_value),
                &lags[1..],
                &a.autocorrelation[1..],
                i,
            ));
            let p = a
                .independence
                .map_or("-".to_string(), |t| format!("{:.3}", t.p_value));
            cross.push(Series::new(
                format!("{} (p = {p})", m.name),
                &lags,
                &a.cross_correlation,
                i,
            ));
            band = (band.0.max(a.auto_band), band.1.max(a.cross_band), a.lags);
        }
    }
    let mut panels = vec![
        Panel {
            title: format!("Measured and model outputs, {which} (offsets removed)"),
            x_label: "t / s".into(),
            y_label: data.output_name.clone(),
            series: fits,
            log_y: false,
        },
        Panel {
            title: format!("Residuals y - yhat, {which}"),
            x_label: "t / s".into(),
            y_label: data.output_name.clone(),
            series: resid_series,
            log_y: false,
        },
    ];
    if !auto.is_empty() {
        let ends = [0.0, band.2 as f64];
        let line = |name: &str, v: f64| Series::new(name, &ends, &[v, v], 7).dashed();
        auto.push(line("99 % band", band.0));
        auto.push(line("", -band.0));
        cross.push(line("99 % band", band.1));
        cross.push(line("", -band.1));
        panels.push(Panel {
            title: "Autocorrelation of the residuals (lags 1..M)".into(),
            x_label: "lag / samples".into(),
            y_label: "r_e".into(),
            series: auto,
            log_y: false,
        });
        panels.push(Panel {
            title: "Cross-correlation of the residuals with past inputs".into(),
            x_label: "lag / samples".into(),
            y_label: "r_eu".into(),
            series: cross,
            log_y: false,
        });
    }
    render_panels(path, &panels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_percent_by_hand() {
        // ||e|| = sqrt(0.07), ||y - 2.5|| = sqrt(5): 100 (1 - 0.1183216) = 88.16784.
        let f = fit_percent(&[1.0, 2.0, 3.0, 4.0], &[1.1, 1.9, 3.2, 3.9]);
        assert!((f - 88.167_840_4).abs() < 1e-6, "{f}");
    }

    #[test]
    fn fpe_and_aic_follow_matlab() {
        let s = stats(&[1.0, 2.0, 3.0, 4.0], &[1.1, 1.9, 3.2, 3.9], 1);
        let v = 0.07 / 4.0;
        assert!((s.mse - v).abs() < 1e-15);
        assert!((s.fpe - v * 1.25 / 0.75).abs() < 1e-15);
        let aic = 4.0 * v.ln() + 2.0 + 4.0 * ((2.0 * std::f64::consts::PI).ln() + 1.0);
        assert!((s.aic - aic).abs() < 1e-12);
    }
}
