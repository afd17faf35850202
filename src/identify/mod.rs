//! System identification from lab records (the paper's section 3, for any input): several
//! candidate models (process models with a continuous delay, ARX) fitted to one record, compared
//! by fit percent, MSE, FPE and AIC, checked on validation data when there are some and by a
//! residual analysis; every process model is a [`Plant`] the rest of ibl-gpu reads.
//!
//! The global search runs on the CPU (rayon batch over thousands of candidate open-loop
//! responses); the GPU evaluator computes closed loops and is not used here.

pub mod arx;
pub mod data;
pub mod process;
pub mod report;
pub mod resid;

use std::borrow::Cow;
use std::str::FromStr;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::plant::model::Plant;

pub use arx::{Arx, ArxOrders, ArxResult, ArxSearch};
pub use data::{
    LoadOptions, Lowpass, Offset, Prepared, Preprocess, Record, TimeUnit, load, load_csv, load_mat,
    prepare, read_csv,
};
pub use process::{Search, Structure};
pub use report::{Criterion, Stats};

/// One model structure to fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum ModelChoice {
    Process(Structure),
    /// ARX with the orders chosen over [`Options::arx`].
    Arx,
}

impl FromStr for ModelChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        if s.trim().eq_ignore_ascii_case("arx") {
            Ok(ModelChoice::Arx)
        } else {
            s.parse::<Structure>()
                .map(ModelChoice::Process)
                .map_err(|_| {
                    Error::invalid(
                        "--models",
                        format!("'{s}'; expected P1D, P2D, P2DU, P3D, P1DZ, P2DZ or ARX"),
                    )
                })
        }
    }
}

/// Parses "P1D,P2D,ARX" or "all".
pub fn parse_models(list: &str) -> Result<Vec<ModelChoice>> {
    if list.trim().eq_ignore_ascii_case("all") {
        let mut all: Vec<ModelChoice> = Structure::ALL
            .into_iter()
            .map(ModelChoice::Process)
            .collect();
        all.push(ModelChoice::Arx);
        return Ok(all);
    }
    let mut out: Vec<ModelChoice> = Vec::new();
    for part in list.split(',').filter(|p| !p.trim().is_empty()) {
        let m: ModelChoice = part.parse()?;
        if !out.contains(&m) {
            out.push(m);
        }
    }
    if out.is_empty() {
        return Err(Error::invalid("--models", "no model named"));
    }
    Ok(out)
}

/// What to fit and how.
#[derive(Debug, Clone, Serialize)]
pub struct Options {
    pub models: Vec<ModelChoice>,
    pub search: Search,
    pub arx: ArxSearch,
    pub select: Criterion,
    /// Lags of the residual analysis.
    pub lags: usize,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            models: parse_models("all").expect("the built-in list parses"),
            search: Search::default(),
            arx: ArxSearch::default(),
            select: Criterion::default(),
            lags: resid::DEFAULT_LAGS,
        }
    }
}

/// Data to check the models on.
#[derive(Debug, Clone, Copy)]
pub enum Validation<'a> {
    None,
    /// Estimate on the first fraction of the record, validate on the rest (the model runs on
    /// across the split, so its state there is the one the estimation part left).
    Split(f64),
    /// A second experiment, prepared the same way and sampled at the same Ts.
    Data(&'a Prepared),
}

/// A fitted model of either kind.
#[derive(Debug, Clone)]
pub enum Model {
    Process {
        plant: Plant,
        /// Estimated constant output level, when the preprocessing leaves one.
        level: Option<f64>,
    },
    Arx(Arx),
}

/// A model's figures on validation data.
#[derive(Debug, Clone)]
pub struct Checked {
    pub stats: Stats,
    /// The model's output on the validation samples.
    pub yhat: Vec<f64>,
    /// The output level re-estimated on a second experiment (process models with a level).
    pub level: Option<f64>,
}

/// One model with its output on the record and its figures of merit.
#[derive(Debug, Clone)]
pub struct Fitted {
    /// "P2D", or "ARX[2 2 1]".
    pub name: String,
    pub model: Model,
    /// The model's simulated output on the estimation samples.
    pub yhat: Vec<f64>,
    /// Figures on the estimation samples.
    pub stats: Stats,
    pub validation: Option<Checked>,
    /// On the validation samples when there are some, else on the estimation samples.
    pub residuals: Option<resid::Analysis>,
    /// Simulations the fit took.
    pub evaluations: usize,
}

impl Fitted {
    /// The plant when it is a process model.
    pub fn usable_plant(&self) -> Option<&Plant> {
        match &self.model {
            Model::Process { plant, .. } => Some(plant),
            Model::Arx(_) => None,
        }
    }
}

/// The validation samples, kept for the report and the figure.
#[derive(Debug, Clone)]
pub struct ValidationSet {
    /// "split" or "file".
    pub kind: &'static str,
    pub t: Vec<f64>,
    pub y: Vec<f64>,
    /// Index of the first validation sample in the record (0 for a file).
    pub start: usize,
}

/// The result: every model, the winner.
#[derive(Debug, Clone)]
pub struct Identification {
    pub models: Vec<Fitted>,
    pub winner: usize,
    pub select: Criterion,
    /// Whether the winner was chosen on validation data (by fit percent there).
    pub chosen_on_validation: bool,
    /// Samples the models were estimated on.
    pub estimation_samples: usize,
    pub validation: Option<ValidationSet>,
    /// The ARX search: delays compared, orders tried.
    pub arx: Option<ArxResult>,
    /// Models left out and why; orders on the edge of their range.
    pub notes: Vec<String>,
}

impl Identification {
    pub fn winner(&self) -> &Fitted {
        &self.models[self.winner]
    }

    /// The figures the winner is chosen by, one per model.
    fn ranking_stats(&self) -> Vec<Stats> {
        self.models
            .iter()
            .map(|m| match (&m.validation, self.chosen_on_validation) {
                (Some(v), true) => v.stats,
                _ => m.stats,
            })
            .collect()
    }

    fn criterion(&self) -> Criterion {
        if self.chosen_on_validation {
            Criterion::Fit
        } else {
            self.select
        }
    }

    /// The winner when it is a process model, else the best process model by the same ranking.
    pub fn chosen_plant(&self) -> Option<(&Fitted, &Plant)> {
        if let Some(p) = self.winner().usable_plant() {
            return Some((self.winner(), p));
        }
        let usable: Vec<usize> = (0..self.models.len())
            .filter(|&i| self.models[i].usable_plant().is_some())
            .collect();
        let all = self.ranking_stats();
        let stats: Vec<Stats> = usable.iter().map(|&i| all[i]).collect();
        let best = usable[self.criterion().best(&stats)?];
        let m = &self.models[best];
        Some((m, m.usable_plant()?))
    }
}

/// Fits every model in `opts` to `data` and marks the winner by `opts.select`.
pub fn identify(data: &Prepared, opts: &Options) -> Result<Identification> {
    identify_with(data, Validation::None, opts)
}

/// Fits every model in `opts`, checks them on `validation` and marks the winner: the best fit
/// percent on the validation data when there are some, else the best by `opts.select`.
pub fn identify_with(
    data: &Prepared,
    validation: Validation,
    opts: &Options,
) -> Result<Identification> {
    if opts.models.is_empty() {
        return Err(Error::invalid("--models", "no model to fit"));
    }
    opts.search.validate()?;
    data::check_memory(data.len(), "record")?;
    let est: Cow<Prepared> = match validation {
        Validation::Split(f) => {
            if !(f > 0.0 && f < 1.0) {
                return Err(Error::invalid(
                    "--split",
                    format!("{f}: the estimation fraction must lie strictly between 0 and 1"),
                ));
            }
            Cow::Owned(data.head((f * data.len() as f64).round() as usize)?)
        }
        Validation::Data(v) => {
            if (v.ts - data.ts).abs() > 1e-6 * data.ts {
                return Err(Error::invalid(
                    "--validate",
                    format!(
                        "the validation record is sampled at Ts = {} s, the estimation record at {} s; they must agree",
                        v.ts, data.ts
                    ),
                ));
            }
            data::check_memory(v.len(), "validation record")?;
            Cow::Borrowed(data)
        }
        Validation::None => Cow::Borrowed(data),
    };
    let est = est.as_ref();

    let mut models = Vec::new();
    let mut arx_result = None;
    let mut notes = Vec::new();
    let several = opts.models.len() > 1;
    for &choice in &opts.models {
        match choice {
            ModelChoice::Process(s) => {
                let np = s.n_params(est.fit_level);
                if est.len() < 2 * np {
                    let why = format!(
                        "{} has {np} parameters; {} samples are too few (at least {})",
                        s.name(),
                        est.len(),
                        2 * np
                    );
                    if several {
                        notes.push(format!("{why}: skipped"));
                        continue;
                    }
                    return Err(Error::invalid("record", why));
                }
                let f = process::fit(s, est, &opts.search)?;
                models.push(Fitted {
                    name: s.name().to_string(),
                    stats: report::stats(&est.y, &f.yhat, f.n_params),
                    model: Model::Process {
                        plant: f.plant,
                        level: f.level,
                    },
                    yhat: f.yhat,
                    validation: None,
                    residuals: None,
                    evaluations: f.evaluations,
                });
            }
            ModelChoice::Arx => {
                if !arx::supported(est.len(), &opts.arx) && several {
                    notes.push(format!(
                        "ARX skipped: {} samples are too few for its orders",
                        est.len()
                    ));
                    continue;
                }
                let r = arx::search(&est.u, &est.y, &opts.arx, est.ts)?;
                let m = r.model.clone();
                let yhat = m.simulate(&est.u, est.u_init);
                let o = m.orders;
                if est.offset == Offset::None {
                    notes.push(
                        "ARX has no intercept: with --offset none the rest levels stay in the data and bias it"
                            .into(),
                    );
                }
                notes.extend(r.notes.iter().cloned());
                models.push(Fitted {
                    name: format!("ARX[{} {} {}]", o.na, o.nb, o.nk),
                    stats: report::stats(&est.y, &yhat, m.n_params()),
                    yhat,
                    validation: None,
                    residuals: None,
                    evaluations: r.tried.len() + r.delays.len(),
                    model: Model::Arx(m),
                });
                arx_result = Some(r);
            }
        }
    }
    if models.is_empty() {
        return Err(Error::invalid(
            "record",
            format!(
                "{} samples are too few for any of the models asked for",
                est.len()
            ),
        ));
    }

    let validation_set = match validation {
        Validation::None => None,
        Validation::Split(_) => Some(ValidationSet {
            kind: "split",
            t: data.t[est.len()..].to_vec(),
            y: data.y[est.len()..].to_vec(),
            start: est.len(),
        }),
        Validation::Data(v) => Some(ValidationSet {
            kind: "file",
            t: v.t.clone(),
            y: v.y.clone(),
            start: 0,
        }),
    };
    for m in &mut models {
        let (checked, res) = check(m, est, data, validation, opts.lags)?;
        m.validation = checked;
        m.residuals = res;
    }

    let chosen_on_validation = validation_set.is_some();
    let mut id = Identification {
        models,
        winner: 0,
        select: opts.select,
        chosen_on_validation,
        estimation_samples: est.len(),
        validation: validation_set,
        arx: arx_result,
        notes,
    };
    id.winner = id.criterion().best(&id.ranking_stats()).ok_or_else(|| {
        Error::invalid(
            "identification",
            "no model reproduces the record (every fit is unstable)",
        )
    })?;
    Ok(id)
}

/// A model's validation figures and residual analysis.
fn check(
    m: &Fitted,
    est: &Prepared,
    data: &Prepared,
    validation: Validation,
    lags: usize,
) -> Result<(Option<Checked>, Option<resid::Analysis>)> {
    // The model's simulated output on the validation samples, with the level it uses there.
    let simulated = |u: &[f64], u_init: f64, ts: f64| -> Result<Vec<f64>> {
        Ok(match &m.model {
            Model::Process { plant, level } => process::simulate(plant, ts, u, u_init)?
                .into_iter()
                .map(|v| v + level.unwrap_or(0.0))
                .collect(),
            Model::Arx(a) => a.simulate(u, u_init),
        })
    };
    let np = m.stats.n_params;
    let (checked, e, eu) = match validation {
        Validation::None => {
            let (e, eu) = residuals(m, &est.u, &est.y, 0);
            (None, e, eu)
        }
        Validation::Split(_) => {
            let at = est.len();
            let whole = simulated(&data.u, data.u_init, data.ts)?;
            let yhat = whole[at..].to_vec();
            let stats = report::stats(&data.y[at..], &yhat, np);
            let (e, eu) = match &m.model {
                Model::Process { .. } => (
                    data.y[at..].iter().zip(&yhat).map(|(a, b)| a - b).collect(),
                    data.u[at..].to_vec(),
                ),
                Model::Arx(_) => residuals(m, &data.u, &data.y, at),
            };
            (
                Some(Checked {
                    stats,
                    yhat,
                    level: None,
                }),
                e,
                eu,
            )
        }
        Validation::Data(v) => {
            let (yhat, level) = match &m.model {
                Model::Process { plant, level } => {
                    let sim = process::simulate(plant, v.ts, &v.u, v.u_init)?;
                    // The output level belongs to each experiment (MATLAB's compare likewise
                    // estimates initial conditions): re-estimated here by least squares.
                    let lv = level.map(|_| {
                        v.y.iter().zip(&sim).map(|(a, b)| a - b).sum::<f64>() / v.len() as f64
                    });
                    (
                        sim.iter()
                            .map(|s| s + lv.unwrap_or(0.0))
                            .collect::<Vec<_>>(),
                        lv,
                    )
                }
                Model::Arx(_) => (simulated(&v.u, v.u_init, v.ts)?, None),
            };
            let stats = report::stats(&v.y, &yhat, np);
            let (e, eu) = match &m.model {
                Model::Process { .. } => (
                    v.y.iter().zip(&yhat).map(|(a, b)| a - b).collect(),
                    v.u.clone(),
                ),
                Model::Arx(_) => residuals(m, &v.u, &v.y, 0),
            };
            (Some(Checked { stats, yhat, level }), e, eu)
        }
    };
    Ok((checked, resid::analyse(&e, &eu, lags)))
}

/// A model's residuals on (u, y) from sample `from` on, with the inputs aligned with them:
/// output errors for a process model (its noise model is 1), one-step prediction errors for
/// ARX (noise model 1/A).
fn residuals(m: &Fitted, u: &[f64], y: &[f64], from: usize) -> (Vec<f64>, Vec<f64>) {
    match &m.model {
        Model::Process { .. } => (
            y[from..]
                .iter()
                .zip(&m.yhat[from..])
                .map(|(a, b)| a - b)
                .collect(),
            u[from..].to_vec(),
        ),
        Model::Arx(a) => {
            let first = a.orders.first_row();
            let e = a.residuals(u, y);
            let skip = from.saturating_sub(first).min(e.len());
            let start = first.max(from).min(u.len());
            (
                e[skip..].to_vec(),
                u[start..start + e.len() - skip].to_vec(),
            )
        }
    }
}
